"""Multiple shooting: a trial cut into segments that start from states of their own, tied by continuity.

Single shooting simulates each trial from its first sample; its cost is a function of the
parameters alone, and on long or weakly informative trials it can be rough, with valleys far
from the truth (a slider that drifted to the wrong side of its stick-slip early spoils every
later sample).  Multiple shooting (Bock & Plitt 1984; Ribeiro et al. 2020 for why it smooths the
cost) cuts every trial into ``S`` segments of equal length.  Segment 0 starts at the strapping
pose as in single shooting; segment ``s >= 1`` starts from a state ``Z_s`` that is an unknown of
its own, and the *defects* ``z_end(s-1) - Z_s`` (where the previous segment ended, minus where
this one starts) join the residuals, weighted so that 10 um / 1 mrad of mismatch counts like
one standard deviation of a measurement.  The start states come from the data where it has
them (the draw-wire displacements d1-d3) and from a single-shooting rollout elsewhere, so the
first iterates already follow the measurements.

The segments are independent given their start states, so they run as parallel lanes
(``jax.vmap``): the sequential horizon is ``T / S`` steps.  The Jacobian is central differences:
the parameters' columns as in single shooting, and one column per state entry per *colour*
(odd and even segments are perturbed together: a measured sample depends on at most two
adjacent segments, and a defect's dependence on the next segment's start is known exactly),
so ``2 k + 4 n_z`` lanes per trial whatever ``S`` is (``n_z`` = 53 state entries,
``Simulator.state_size``).

:func:`solve` runs Levenberg-Marquardt on the lifted unknowns ``[u | V]`` and returns the
parameters ``u``; ``fitting.run_fit`` then finishes in single shooting from them (which also
makes the intervals those of the single-shooting model), so the result is a single-shooting
optimum reached from a better start.  fit/README.md, "Multiple shooting", has the measured
figures.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import jax
import jax.numpy as jnp
import numpy as np

from coexos_id.identify import residuals as F
from coexos_id.physics.forces import SimConfig, default_sim_config, initial_tissue_state
from coexos_id.physics.sim import Simulator

log = logging.getLogger("coexos_id.identify.residuals")

DEFECT_FRACTION = 0.1      # a defect of 0.1 x Simulator.state_scale() weighs one unit of residual


@dataclasses.dataclass(frozen=True)
class Segmentation:
    """How the (padded) trials of a batch are cut: ``n_seg`` segments of ``n_log`` log samples each."""
    n_seg: int
    n_log: int         # log samples per segment
    substeps: int

    @classmethod
    def of(cls, sim: Simulator, n_sim_steps: int, n_seg: int) -> "Segmentation":
        n_log_total = n_sim_steps // sim.substeps
        if n_seg < 2:
            raise ValueError("multiple shooting needs at least 2 segments")
        if n_log_total < 2 * n_seg:
            raise ValueError(f"{n_seg} segments of a {n_log_total}-sample trial: fewer than 2 samples each")
        return cls(n_seg, -(-n_log_total // n_seg), sim.substeps)

    def split(self, q_ref, qd_ref):
        """(T, 5) references -> (n_seg, n_log * substeps, 5), the tail held at the last sample."""
        n = self.n_seg * self.n_log * self.substeps
        pad = n - q_ref.shape[0]
        q = jnp.concatenate([q_ref, jnp.repeat(q_ref[-1:], pad, 0)])
        qd = jnp.concatenate([qd_ref, jnp.zeros((pad, qd_ref.shape[1]), qd_ref.dtype)])
        shape = (self.n_seg, self.n_log * self.substeps, q_ref.shape[1])
        return q.reshape(shape), qd.reshape(shape)


def make_segment_functions(sim: Simulator, layout: F.FitLayout, cfg: SimConfig, seg: Segmentation):
    """Pure ``residual(u, Z, trial) -> (r (R,), z_end (S-1, n_z))`` and ``starts(u, trial) -> (S-1, n_z)``.

    ``residual``: the trial's weighted residuals (as ``fit.make_trial_residual``) with segment
    ``s >= 1`` started from ``Z[s-1]``, and where segments 0..S-2 ended.  ``starts``: the
    segment starts of one continuous (single-shooting) rollout.
    """
    pre = F.trial_prelude(sim, layout)

    def references(u, trial):
        x, p = pre.physical(u, trial)
        q_ref, qd_ref = F.drive_reference(trial, p)
        dtype = sim.mx.opt.timestep.dtype
        z0 = sim.pack_state(sim.initial_qpos(q_ref[0].astype(dtype)), jnp.zeros(sim.mj.nv, dtype),
                            initial_tissue_state(dtype))
        qs, qds = seg.split(q_ref, qd_ref)
        return x, p, z0, qs, qds

    def residual(u, Z, trial):
        x, p, z0, qs, qds = references(u, trial)
        run = lambda q, qd, z: sim.rollout_from(p, trial.cond, q, qd, cfg, z)
        traj, z_end = jax.vmap(run)(qs, qds, jnp.concatenate([z0[None], Z]))
        n = seg.n_seg * seg.n_log
        time = jnp.arange(n, dtype=traj.time_s.dtype) * sim.log_dt
        r = pre.measurement_residual(x, trial, time, traj.qpos.reshape(n, -1), traj.torque_sensor_nm.reshape(n, -1))
        return r, z_end[:-1]

    def starts(u, trial):
        _, p, z0, qs, qds = references(u, trial)

        def one(z, refs):
            return sim.rollout_from(p, trial.cond, refs[0], refs[1], cfg, z)[1], z

        _, zs = jax.lax.scan(one, z0, (qs, qds))
        return zs[1:]

    return residual, starts


def _row_segments(trial: F.TrialData, taus: tuple[float, float], seg: Segmentation, log_dt: float) -> np.ndarray:
    """(R, 2): the segments whose trajectory rows the interpolation of each residual row reads."""
    n = seg.n_seg * seg.n_log
    out = []
    for tau, width in zip(taus, (3, 5)):
        x = np.clip((np.asarray(trial.t_meas) - tau) / log_dt, 0.0, n - 1.000001)
        i = np.floor(x).astype(int)
        pair = np.stack([i // seg.n_log, (i + 1) // seg.n_log], axis=1)
        out.append(np.repeat(pair, width, axis=0))
    return np.concatenate(out)


@dataclasses.dataclass(frozen=True)
class Lifted:
    """A problem in multiple-shooting form: unknowns ``w = [u | V]``, ``evaluate(w, jacobian) -> (r, J|None)``."""
    w0: np.ndarray
    n_u: int
    segmentation: Segmentation
    evaluate: object
    max_defect: object          # w -> largest defect in units of Simulator.state_scale()


def lift(pb, u0: np.ndarray, n_seg: int, fd_step: float) -> Lifted:
    """The multiple-shooting form of a ``fitting.Problem`` around ``u0``.

    ``V`` scales the segment starts: ``Z = Z0 + scale * V`` with ``Z0`` from :func:`make_segment_functions`'
    ``starts`` at ``u0`` and the measured d1-d3 written in (``V = 0`` in ``w0``).
    """
    sim, layout, batch = pb.sim, pb.layout, pb.batch
    seg = Segmentation.of(sim, int(batch.q_ref.shape[1]), n_seg)
    residual, starts = make_segment_functions(sim, layout, default_sim_config(), seg)
    lanes = jax.jit(jax.vmap(jax.vmap(residual), in_axes=(0, 0, None)))
    n_t, nz, k = len(pb.trials), sim.state_size, len(layout.trial_names())
    cols = [layout.trial_columns(i) for i in range(n_t)]
    scale = sim.state_scale()
    d_scale = DEFECT_FRACTION * scale
    pre = F.trial_prelude(sim, layout)

    U0 = np.stack([u0[c] for c in cols])
    Z0 = np.array(jax.jit(jax.vmap(starts))(U0, batch))                  # (n_t, S-1, nz), writable
    # Where the data has the state, start there: the draw-wire displacements d1-d3 at each segment start.
    t_start = np.arange(1, n_seg) * seg.n_log * sim.log_dt
    slider_q = np.array(sim.idx.slider_qpos[:3])
    for t in range(n_t):
        tau_d = pre.offsets(np.asarray(F.to_physical(U0[t], pre.lo, pre.hi)))[0]
        tm = np.asarray(batch.t_meas[t]) - tau_d
        dm = np.asarray(batch.d_meas[t])
        ok = np.asarray(batch.d_weight[t]) > 0
        for j, q in enumerate(slider_q):
            if ok[:, j].any():
                Z0[t, :, q] = np.interp(t_start, tm[ok[:, j]], dm[ok[:, j], j])

    n_u, n_v = layout.size, n_t * (n_seg - 1) * nz
    colours = [list(range(1, n_seg, 2)), list(range(2, n_seg, 2))]
    colours = [c for c in colours if c]
    h = fd_step

    def split(w):
        return w[:n_u], w[n_u:].reshape(n_t, n_seg - 1, nz)

    def call(U, V):
        """U (L, n_t, k), V (L, n_t, S-1, nz) -> residual rows (L, n_t, R), defects (L, n_t, S-1, nz)."""
        Z = Z0[None] + scale * V
        R, Zend = F.call_padded(lanes, (U, Z), batch)     # size-1 axes take a slow path on a CPU
        return R, (Zend - Z) / d_scale

    def evaluate(w, jacobian: bool):
        u, V = split(w)
        U = np.stack([u[c] for c in cols])
        if not jacobian:
            R, D = call(U[None], V[None])
            return _stack(pb, u, R[0], D[0]), None
        E = np.concatenate([np.eye(k), -np.eye(k)]) * h
        Ul = [U[None] + E[:, None, :]]
        Vl = [np.repeat(V[None], 2 * k, 0)]
        for c in colours:
            for sign in (1.0, -1.0):
                VV = np.repeat(V[None], nz, 0)
                for j in range(nz):
                    VV[j, :, np.array(c) - 1, j] += sign * h
                Vl.append(VV)
                Ul.append(np.repeat(U[None], nz, 0))
        Ul.append(U[None])
        Vl.append(V[None])
        R, D = call(np.concatenate(Ul), np.concatenate(Vl))
        r = _stack(pb, u, R[-1], D[-1])
        J = np.zeros((r.size, n_u + n_v))
        if pb.prior is not None:
            n_p = int(np.isfinite(pb.prior.mean).sum())
            J[r.size - n_p:, :n_u] = pb.prior.jacobian(np.asarray(F.dphys_du(u, pb.lo, pb.hi)))
        n_r = R.shape[2]
        d_rows = lambda t: n_t * n_r + t * (n_seg - 1) * nz           # first defect row of trial t
        v_col = lambda t, s, j: n_u + (t * (n_seg - 1) + (s - 1)) * nz + j   # start of segment s >= 1
        # Parameter columns.
        for t in range(n_t):
            dR = (R[:k, t] - R[k:2 * k, t]) / (2 * h)
            dD = (D[:k, t] - D[k:2 * k, t]) / (2 * h)
            J[t * n_r:(t + 1) * n_r, cols[t]] = dR.T
            J[d_rows(t):d_rows(t) + (n_seg - 1) * nz, cols[t]] = dD.reshape(k, -1).T
        # State columns, colour by colour.
        base = 2 * k
        for c in colours:
            Rp, Rm = R[base:base + nz], R[base + nz:base + 2 * nz]
            Dp, Dm = D[base:base + nz], D[base + nz:base + 2 * nz]
            base += 2 * nz
            for t in range(n_t):
                taus = pre.offsets(np.asarray(F.to_physical(U[t], pre.lo, pre.hi)))
                owner = _row_segments(jax.tree.map(lambda a: a[t], batch), taus, seg, sim.log_dt)
                dR = (Rp[:, t] - Rm[:, t]) / (2 * h)                    # (nz, R)
                dD = (Dp[:, t] - Dm[:, t]) / (2 * h)                    # (nz, S-1, nz)
                for s in c:
                    rows = np.flatnonzero((owner == s).any(axis=1))
                    for j in range(nz):
                        J[t * n_r + rows, v_col(t, s, j)] = dR[j, rows]
                        if s <= n_seg - 2:           # where segment s ends: defect s (vs start of s + 1)
                            J[d_rows(t) + s * nz:d_rows(t) + (s + 1) * nz, v_col(t, s, j)] = dD[j, s]
                        # Defect s - 1 is (end of s - 1) - (start of s): exactly -scale / d_scale in entry j.
                        J[d_rows(t) + (s - 1) * nz + j, v_col(t, s, j)] = -scale[j] / d_scale[j]
        return r, J

    def max_defect(w):
        u, V = split(w)
        D = call(np.stack([u[c] for c in cols])[None], V[None])[1][0]
        return float(DEFECT_FRACTION * np.max(np.abs(D)))

    return Lifted(np.concatenate([u0, np.zeros(n_v)]), n_u, seg, evaluate, max_defect)


def solve(pb, u0: np.ndarray, n_seg: int, max_iterations: int, tolerance: float, lambda0: float,
          max_step: float, fd_step: float) -> tuple[np.ndarray, dict]:
    """Levenberg-Marquardt on the lifted unknowns of :func:`lift`; returns ``(u, info)``.

    ``info``: segments, iterations, cost history and the largest defect at the end (in units of
    ``Simulator.state_scale()``).
    """
    lifted = lift(pb, u0, n_seg, fd_step)
    n_u, w = lifted.n_u, lifted.w0
    r, J = lifted.evaluate(w, True)
    cost = 0.5 * float(r @ r)
    history, lam, it = [cost], lambda0, 0
    log.info("multiple shooting: %d segments of %d samples per trial, %d state unknowns; cost %.6g at the start",
             n_seg, lifted.segmentation.n_log, w.size - n_u, cost)
    for it in range(1, max_iterations + 1):
        accepted = False
        for _ in range(10):
            dw = F.lm_step(J, r, lam)
            if max_step > 0 and np.max(np.abs(dw[:n_u])) > max_step:
                dw = dw * (max_step / np.max(np.abs(dw[:n_u])))
            r_new, _ = lifted.evaluate(w + dw, False)
            cost_new = 0.5 * float(r_new @ r_new) if np.all(np.isfinite(r_new)) else math.inf
            if cost_new < cost:
                accepted = True
                break
            lam *= 4.0
        if not accepted:
            break
        rel = (cost - cost_new) / max(cost, 1e-300)
        w, cost, lam = w + dw, cost_new, max(lam / 3.0, 1e-9)
        history.append(cost)
        r, J = lifted.evaluate(w, True)
        log.info("multiple shooting iteration %d: cost %.6g (lambda %.2g)", it, cost, lam)
        if rel < tolerance:
            break
    return w[:n_u], {"segments": n_seg, "samples_per_segment": lifted.segmentation.n_log, "iterations": it,
                     "cost_history": history, "max_defect_in_scale_units": lifted.max_defect(w)}


def _stack(pb, u, R, D) -> np.ndarray:
    """Residual vector: trials' rows, then defects, then the prior's rows (as ``Problem.evaluate``)."""
    r = np.concatenate([R.reshape(-1), D.reshape(-1)])
    if pb.prior is not None:
        r = np.concatenate([r, pb.prior.residual(np.asarray(F.to_physical(u, pb.lo, pb.hi)))])
    return r
