"""The segments of multiple shooting (:mod:`coexos_id.identify.shooting`) on either engine.

A trial's references are cut into ``S`` segments (:class:`Segmentation`); segment 0 starts at the
strapping pose, segment ``s >= 1`` from a packed state ``Z[s-1]`` (``Simulator.pack_state``).  The
same two functions exist per engine:

* :func:`make_segment_functions` (MJX): pure ``residual(u, Z, trial)`` and ``starts(u, trial)``, the
  segments as ``jax.vmap`` lanes of one compiled program (GPUs, or ``backend = "mjx"``).
* :func:`native_segment_functions` (the C plugin): the same maths in NumPy, every (lane, trial,
  segment) one lane of a single ``mujoco.rollout`` call
  (:func:`coexos_id.physics.backend.rollout_lanes_from`); nothing compiles.

:func:`segment_lanes` picks one by the fit's engine and gives the batched form that
``shooting.lift`` consumes: ``lanes(U (L, n_t, k), Z (L, n_t, S-1, n_z)) -> (R (L, n_t, R),
z_end (L, n_t, S-1, n_z))`` and ``starts(U (n_t, k)) -> (n_t, S-1, n_z)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from coexos_id.identify import jacobians, residuals
from coexos_id.identify.residuals import FitLayout
from coexos_id.physics import backend
from coexos_id.physics.forces import SimConfig, initial_tissue_state
from coexos_id.physics.sim import Simulator


@dataclasses.dataclass(frozen=True)
class Segmentation:
    """How the (padded) trials of a batch are cut: ``n_seg`` segments of ``n_log`` log samples each."""
    n_seg: int
    n_log: int         # log samples per segment
    substeps: int

    @classmethod
    def of(cls, sim: Simulator, n_sim_steps: int, n_seg: int) -> Segmentation:
        n_log_total = n_sim_steps // sim.substeps
        if n_seg < 2:
            raise ValueError("multiple shooting needs at least 2 segments")
        if n_log_total < 2 * n_seg:
            raise ValueError(f"{n_seg} segments of a {n_log_total}-sample trial: fewer than 2 samples each")
        return cls(n_seg, -(-n_log_total // n_seg), sim.substeps)

    def split(self, q_ref, qd_ref, xp=jnp):
        """(T, 5) references -> (n_seg, n_log * substeps, 5), the tail held at the last sample
        (``xp``: ``jax.numpy``, traceable, or ``numpy``)."""
        n = self.n_seg * self.n_log * self.substeps
        pad = n - q_ref.shape[0]
        q = xp.concatenate([q_ref, xp.repeat(q_ref[-1:], pad, 0)])
        qd = xp.concatenate([qd_ref, xp.zeros((pad, qd_ref.shape[1]), qd_ref.dtype)])
        shape = (self.n_seg, self.n_log * self.substeps, q_ref.shape[1])
        return q.reshape(shape), qd.reshape(shape)


def make_segment_functions(sim: Simulator, layout: FitLayout, cfg: SimConfig, seg: Segmentation):
    """Pure ``residual(u, Z, trial) -> (r (R,), z_end (S-1, n_z))`` and ``starts(u, trial) -> (S-1, n_z)`` (MJX).

    ``residual``: the trial's weighted residuals (as ``residuals.make_trial_residual``) with segment
    ``s >= 1`` started from ``Z[s-1]``, and where segments 0..S-2 ended.  ``starts``: the
    segment starts of one continuous (single-shooting) rollout.
    """
    pre = residuals.trial_prelude(sim, layout)

    def references(u, trial):
        x, p = pre.physical(u, trial)
        q_ref, qd_ref = pre.reference(x, p, trial)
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


def native_segment_functions(sim: Simulator, layout: FitLayout, cfg: SimConfig, seg: Segmentation):
    """:func:`make_segment_functions` on the native engine, batched: ``residuals(U (L, n_t, k), Z (L, n_t,
    S-1, n_z), trials) -> (R (L, n_t, R), z_end (L, n_t, S-1, n_z))`` and ``starts(U (n_t, k), trials)
    -> (n_t, S-1, n_z)``; ``trials``: a batch of :class:`~coexos_id.identify.residuals.TrialData`.

    ``residuals``: all ``L x n_t x S`` segments as the lanes of one ``mujoco.rollout`` call (the
    segments of one (lane, trial) share a model); ``starts``: one continuous rollout per trial,
    read at the segment boundaries.  NumPy throughout (``xp=np`` of the shared prelude).
    """
    pre = residuals.trial_prelude(sim, layout)

    def lane_references(U, trials):
        """Per (lane, trial), lane-major: (x, Params, trial, q segments, qd segments)."""
        n_l, n_t = U.shape[:2]
        per_trial = [jax.tree.map(lambda a, i=i: np.asarray(a[i]), trials) for i in range(n_t)]
        out = []
        for lane in range(n_l):
            for i, trial in enumerate(per_trial):
                x, p = pre.physical(U[lane, i], trial, np)
                qs, qds = seg.split(*pre.reference(x, p, trial, np), xp=np)
                out.append((x, p, trial, qs, qds))
        return out

    def lanes_residuals(U, Z, trials):
        U, Z = np.asarray(U, float), np.asarray(Z, float)
        n_l, n_t, S = U.shape[0], U.shape[1], seg.n_seg
        refs = lane_references(U, trials)
        Z = Z.reshape(n_l * n_t, S - 1, -1)
        trajs, z_end = backend.rollout_lanes_from(
            sim, [p for _, p, *_ in refs for _ in range(S)], [tr.cond for _, _, tr, *_ in refs for _ in range(S)],
            [q for *_, qs, _ in refs for q in qs], [qd for *_, qds in refs for qd in qds], cfg,
            [z for j in range(len(refs)) for z in (None, *Z[j])])
        n = S * seg.n_log
        time = np.arange(n) * sim.log_dt
        R = []
        for j, (x, _, trial, _, _) in enumerate(refs):
            segs = trajs[j * S:(j + 1) * S]
            R.append(pre.measurement_residual(x, trial, time, np.concatenate([t.qpos for t in segs]),
                                              np.concatenate([t.torque_sensor_nm for t in segs]), np))
        return np.stack(R).reshape(n_l, n_t, -1), z_end.reshape(n_l, n_t, S, -1)[:, :, :-1]

    def starts(U, trials):
        refs = lane_references(np.asarray(U, float)[None], trials)
        _, zs = backend.rollout_lanes_states(sim, [p for _, p, *_ in refs], [tr.cond for _, _, tr, *_ in refs],
                                             [qs.reshape(-1, qs.shape[-1]) for *_, qs, _ in refs],
                                             [qds.reshape(-1, qds.shape[-1]) for *_, qds in refs], cfg)
        at = seg.n_log * np.arange(1, seg.n_seg)           # the log intervals where segments 1.. start
        return np.stack([z[at] for z in zs])

    return lanes_residuals, starts


def segment_lanes(sim: Simulator, layout: FitLayout, cfg: SimConfig, seg: Segmentation, trials, engine: str):
    """``(lanes(U, Z) -> (R, z_end), starts(U) -> Z0)`` of ``trials`` on ``engine`` (``"native"`` or
    ``"mjx"``), in the batched shapes of :func:`native_segment_functions`; ``Z0`` writable NumPy."""
    if engine == "native":
        res, starts = native_segment_functions(sim, layout, cfg, seg)
        return (lambda U, Z: res(U, Z, trials)), (lambda U: starts(U, trials))
    if engine != "mjx":
        raise ValueError(f"engine must be 'native' or 'mjx', got {engine!r}")
    residual, starts = make_segment_functions(sim, layout, cfg, seg)
    program = jax.jit(jax.vmap(jax.vmap(residual), in_axes=(0, 0, None)))
    # size-1 axes take a slow path on a CPU: jacobians.call_padded pads them
    return ((lambda U, Z: jacobians.call_padded(program, (U, Z), trials)),
            (lambda U: np.array(jax.jit(jax.vmap(starts))(U, trials))))
