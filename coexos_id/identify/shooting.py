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

The segments are independent given their start states, so they run as parallel lanes on the
fit's engine (:mod:`coexos_id.identify.shooting_lanes`; ``FitProblem.engine``): on the native one
(a CPU) every segment of every lane and trial is a lane of one ``mujoco.rollout`` call, on MJX the
lanes of one ``jax.vmap``-ed program; the sequential horizon is ``T / S`` steps.  The Jacobian
is central differences: the parameters' columns as in single shooting, and one column per state
entry per *colour* (odd and even segments are perturbed together: a measured sample depends on at
most two adjacent segments, and a defect's dependence on the next segment's start is known exactly),
so ``2 k + 4 n_z`` lanes per trial whatever ``S`` is (``n_z`` = 53 state entries,
``Simulator.state_size``).

:func:`solve` runs the package's Levenberg-Marquardt loop (``optimize.levenberg_marquardt``) on
the lifted unknowns ``[u | V]`` and returns the parameters ``u``; ``run.run_fit`` then finishes in
single shooting from them (which also
makes the intervals those of the single-shooting model), so the result is a single-shooting
optimum reached from a better start.  fit/README.md, "Multiple shooting", has the measured
figures.
"""

from __future__ import annotations

import dataclasses
import logging

import jax
import numpy as np

from coexos_id.identify import optimize, residuals
from coexos_id.identify.problem import FitProblem
from coexos_id.identify.residuals import TrialData, dphys_du, to_physical
from coexos_id.identify.shooting_lanes import Segmentation, segment_lanes

log = logging.getLogger(__package__)        # "coexos_id.identify"

DEFECT_FRACTION = 0.1      # a defect of 0.1 x Simulator.state_scale() weighs one unit of residual


def _row_segments(trial: TrialData, taus: tuple[float, float], seg: Segmentation, log_dt: float) -> np.ndarray:
    """(R, 2): the segments whose trajectory rows the interpolation of each residual row reads."""
    n = seg.n_seg * seg.n_log
    out = []
    for tau, width in zip(taus, (3, 5)):
        x = np.clip(np.asarray(residuals.reading_times(trial, tau, np)) / log_dt, 0.0, n - 1.000001)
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


def lift(pb: FitProblem, u0: np.ndarray, n_seg: int, fd_step: float) -> Lifted:
    """The multiple-shooting form of a :class:`FitProblem` around ``u0``, in the problem's simulation settings.

    ``V`` scales the segment starts: ``Z = Z0 + scale * V`` with ``Z0`` from the segments' ``starts``
    (``shooting_lanes.segment_lanes``, on ``pb.engine``) at ``u0`` and the measured d1-d3 written in
    (``V = 0`` in ``w0``).  The sensor errors are not profiled in this stage: a torque offset is a mean
    over the whole trial, so every segment's start would move every segment's rows and the lifted
    Jacobian's colouring (one segment per column group) would not hold; the single-shooting stage that
    follows profiles them.
    """
    sim, layout = pb.sim, pb.layout
    batch = pb.batch if pb.batch.sensor_model is None else \
        dataclasses.replace(pb.batch, sensor_model=np.zeros_like(pb.batch.sensor_model))
    seg = Segmentation.of(sim, int(batch.q_ref.shape[1]), n_seg)
    lanes, starts = segment_lanes(sim, layout, pb.sim_config, seg, batch, pb.engine)
    n_t, nz = len(pb.trials), sim.state_size
    cols = [layout.trial_columns(i) for i in range(n_t)]
    scale = sim.state_scale()
    U0 = np.stack([u0[c] for c in cols])
    Z0 = starts(U0)                                                      # (n_t, S-1, nz), writable
    _write_measured_starts(pb, seg, U0, Z0)
    n_u, n_v = layout.size, n_t * (n_seg - 1) * nz

    def split(w):
        return w[:n_u], w[n_u:].reshape(n_t, n_seg - 1, nz)

    def call(U, V):
        """U (L, n_t, k), V (L, n_t, S-1, nz) -> residual rows (L, n_t, R), defects (L, n_t, S-1, nz)."""
        Z = Z0[None] + scale * V
        R, Zend = lanes(U, Z)
        return R, (Zend - Z) / (DEFECT_FRACTION * scale)

    def evaluate(w, jacobian: bool):
        u, V = split(w)
        U = np.stack([u[c] for c in cols])
        if not jacobian:
            R, D = call(U[None], V[None])
            return _stack(pb, u, R[0], D[0]), None
        Ul, Vl = _lane_sets(U, V, seg, fd_step)
        R, D = call(Ul, Vl)
        r = _stack(pb, u, R[-1], D[-1])
        return r, _lifted_jacobian(pb, seg, u, U, R, D, r.size, fd_step)

    def max_defect(w):
        u, V = split(w)
        D = call(np.stack([u[c] for c in cols])[None], V[None])[1][0]
        return float(DEFECT_FRACTION * np.max(np.abs(D)))

    return Lifted(np.concatenate([u0, np.zeros(n_v)]), n_u, seg, evaluate, max_defect)


def _write_measured_starts(pb: FitProblem, seg: Segmentation, U0: np.ndarray, Z0: np.ndarray) -> None:
    """Where the data has the state, start there: the draw-wire displacements d1-d3 at each segment
    start (at the trial's draw-wire delay) written into ``Z0`` (n_t, S-1, nz) in place."""
    sim, batch = pb.sim, pb.batch
    pre = residuals.trial_prelude(sim, pb.layout)
    t_start = np.arange(1, seg.n_seg) * seg.n_log * sim.log_dt
    slider_q = np.array(sim.idx.slider_qpos[:3])
    for t in range(Z0.shape[0]):
        tau_d = pre.offsets(np.asarray(to_physical(U0[t], pre.lo, pre.hi)))[0]
        tm = np.asarray(batch.t_meas[t]) - tau_d
        dm = np.asarray(batch.d_meas[t])
        ok = np.asarray(batch.d_weight[t]) > 0
        for j, q in enumerate(slider_q):
            if ok[:, j].any():
                Z0[t, :, q] = np.interp(t_start, tm[ok[:, j]], dm[ok[:, j], j])


def _colours(seg: Segmentation) -> list[list[int]]:
    """Segments >= 1 perturbed together: odd ones, then even ones (a sample depends on two adjacent segments)."""
    return [c for c in (list(range(1, seg.n_seg, 2)), list(range(2, seg.n_seg, 2))) if c]


def _lane_sets(U: np.ndarray, V: np.ndarray, seg: Segmentation, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The lanes of one Jacobian evaluation: ``(U (L, n_t, k), V (L, n_t, S-1, nz))`` with
    ``L = 2k + 2 n_z (colours) + 1``: +-h on each parameter, +-h on each state entry of every segment
    of a colour at once, and the unperturbed point last."""
    k, nz = U.shape[1], V.shape[2]
    E = np.concatenate([np.eye(k), -np.eye(k)]) * h
    Ul = [U[None] + E[:, None, :]]
    Vl = [np.repeat(V[None], 2 * k, 0)]
    for c in _colours(seg):
        for sign in (1.0, -1.0):
            VV = np.repeat(V[None], nz, 0)
            for j in range(nz):
                VV[j, :, np.array(c) - 1, j] += sign * h
            Vl.append(VV)
            Ul.append(np.repeat(U[None], nz, 0))
    Ul.append(U[None])
    Vl.append(V[None])
    return np.concatenate(Ul), np.concatenate(Vl)


def _lifted_jacobian(pb: FitProblem, seg: Segmentation, u: np.ndarray, U: np.ndarray, R: np.ndarray,
                     D: np.ndarray, n_rows: int, h: float) -> np.ndarray:
    """The lifted Jacobian (rows: trials' residuals, defects, prior; columns: ``[u | V]``) from the lanes
    of :func:`_lane_sets`: ``R`` (L, n_t, R) residual rows and ``D`` (L, n_t, S-1, nz) defects."""
    sim, layout, batch = pb.sim, pb.layout, pb.batch
    n_t, k, nz, n_seg, n_u = U.shape[0], U.shape[1], sim.state_size, seg.n_seg, layout.size
    cols = [layout.trial_columns(i) for i in range(n_t)]
    scale = sim.state_scale()
    d_scale = DEFECT_FRACTION * scale
    pre = residuals.trial_prelude(sim, layout)
    J = np.zeros((n_rows, n_u + n_t * (n_seg - 1) * nz))
    if pb.prior is not None:
        n_p = int(np.isfinite(pb.prior.mean).sum())
        J[n_rows - n_p:, :n_u] = pb.prior.jacobian(np.asarray(dphys_du(u, pb.lo, pb.hi)))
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
    for c in _colours(seg):
        Rp, Rm = R[base:base + nz], R[base + nz:base + 2 * nz]
        Dp, Dm = D[base:base + nz], D[base + nz:base + 2 * nz]
        base += 2 * nz
        for t in range(n_t):
            taus = pre.offsets(np.asarray(to_physical(U[t], pre.lo, pre.hi)))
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
    return J


def solve(pb: FitProblem, u0: np.ndarray, n_seg: int, options: optimize.LMOptions,
          fd_step: float) -> tuple[np.ndarray, dict]:
    """Levenberg-Marquardt (``optimize.levenberg_marquardt``) on the lifted unknowns of :func:`lift`.

    ``options``: the loop's settings; the step limit ``max_step`` applies to the parameters only
    (not the segments' start states).  Returns ``(u, info)``; ``info``: segments, iterations, cost
    history and the largest defect at the end (in units of ``Simulator.state_scale()``).
    """
    lifted = lift(pb, u0, n_seg, fd_step)
    n_u, w = lifted.n_u, lifted.w0
    r, J = lifted.evaluate(w, True)
    log.info("multiple shooting: %d segments of %d samples per trial, %d state unknowns; cost %.6g at the start",
             n_seg, lifted.segmentation.n_log, w.size - n_u, 0.5 * float(r @ r))

    def on_step(st):
        log.info("multiple shooting iteration %d: cost %.6g (lambda %.2g)", st.iterations, st.history[-1], st.lam)

    st = optimize.levenberg_marquardt(lambda w, jacobian: (*lifted.evaluate(w, jacobian), None), w, r, J, None,
                                      dataclasses.replace(options, clipped=n_u), final_jacobian=False,
                                      on_step=on_step, label="multiple shooting")
    return st.u[:n_u], {"segments": n_seg, "samples_per_segment": lifted.segmentation.n_log,
                        "iterations": st.iterations, "cost_history": st.history,
                        "max_defect_in_scale_units": lifted.max_defect(st.u)}


def _stack(pb, u, R, D) -> np.ndarray:
    """Residual vector: trials' rows, then defects, then the prior's rows (as ``FitProblem.evaluate``)."""
    r = np.concatenate([R.reshape(-1), D.reshape(-1)])
    if pb.prior is not None:
        r = np.concatenate([r, pb.prior.residual(np.asarray(to_physical(u, pb.lo, pb.hi)))])
    return r
