"""One simulator interface, two engines: ``native`` (the C plugin under C MuJoCo) and ``mjx``.

* ``native`` (:mod:`coexos_id.physics.native`): the whole physics inside ``mj_step``, trials run by
  ``mujoco.rollout`` on all cores, parameters written into pooled model copies (no recompile).
  The default on a CPU: a single trial runs about 100x faster than on MJX there (batch 1), a
  batched sweep about as fast per step as MJX's vmapped program, and nothing compiles (MJX: a minute
  per program).
* ``mjx`` (:class:`coexos_id.physics.sim.Simulator`): differentiable and batched by JAX; the
  engine for GPUs and for exact forward-mode Jacobians.

Both return :class:`~coexos_id.physics.sim.Trajectory` rows sampled the same way (one per log
interval, at its start); ``tests/test_parity.py`` holds every log interval of a trial, started
from the same state, to 1e-9 (measured 6e-14), and free-running trials to the trial's own rounding
sensitivity (a slider passing the falling part of its Stribeck friction is unstable for a few
milliseconds and amplifies any rounding difference: up to 3e-7 over trial III).

    >>> traj = backend.rollout(sim, p, cond, q_ref, qd_ref, cfg)                  # auto: native on a CPU
    >>> trajs = backend.rollout_lanes(sim, [p1, p2], [cond] * 2, [q, q], [qd, qd], cfg)
    >>> trajs, z_ends = backend.rollout_lanes_from(sim, [p] * 2, [cond] * 2, [q, q], [qd, qd], cfg, [z0, z1])
"""

from __future__ import annotations

import copy
import os
import threading
from collections.abc import Sequence

import mujoco
import numpy as np

from coexos_id.model.params import Params
from coexos_id.physics.forces import Condition, SimConfig
from coexos_id.physics.sim import Simulator, Trajectory

BACKENDS = ("auto", "native", "mjx")


def resolve(backend: str = "auto") -> str:
    """``"auto"`` -> ``"native"`` when JAX computes on the CPU, else ``"mjx"``; the others are checked."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend != "auto":
        return backend
    import jax
    return "native" if jax.default_backend() == "cpu" else "mjx"


# ---------------------------------------------------------------------------
# Native: a pool of model copies per (side, time step)

class ModelPool:
    """Compiled native models of one side and time step: ``take(n)`` gives ``n`` distinct copies.

    Each lane of a batch needs its own model (its parameters are model data); copying a compiled
    model costs microseconds, compiling it a quarter of a second.  A caller owns the models it took
    until its next ``take``: a pool belongs to one thread (:func:`pool_for`).
    """

    def __init__(self, side: str, timestep: float, template: mujoco.MjModel | None = None):
        from coexos_id.physics.native import engine
        self.template = engine.native_model(side, timestep) if template is None else copy.copy(template)
        self.models: list[mujoco.MjModel] = []
        self.data: list[mujoco.MjData] = []

    def take(self, n: int) -> list[mujoco.MjModel]:
        while len(self.models) < n:
            self.models.append(copy.copy(self.template))
        return self.models[:n]

    def datas(self, n: int) -> list[mujoco.MjData]:
        while len(self.data) < n:
            self.data.append(mujoco.MjData(self.template))
        return self.data[:n]


_POOLS = threading.local()      # per thread: {(side, time step): ModelPool}
_TEMPLATES: dict[tuple[str, float], mujoco.MjModel] = {}
_TEMPLATES_LOCK = threading.Lock()


def pool_for(sim: Simulator) -> ModelPool:
    """This thread's :class:`ModelPool` for ``sim``'s side and time step (one compile per process)."""
    key = (sim.side, float(sim.dt))
    pools = _POOLS.__dict__.setdefault("pools", {})
    if key not in pools:
        with _TEMPLATES_LOCK:
            if key not in _TEMPLATES:
                _TEMPLATES[key] = ModelPool(*key).template
            pools[key] = ModelPool(*key, template=_TEMPLATES[key])
    return pools[key]


def default_threads(lanes: int) -> int:
    """Threads for ``lanes`` rollouts: every core this process may use, at most one per lane."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:          # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, lanes))


# What one batch of native lanes may hold at once: mujoco.rollout returns the full state after every
# physics step (54 numbers), so a cohort Jacobian of 1,836 lanes x 16,500 steps (0.5 ms) asked for
# 20 GB in one call (measured: the bundled cohort under fit/default.toml, 2026-12-24; at its 0.25 ms since
# session 20, twice the steps).
# Lanes run in batches of at most this many bytes of states, sensors and controls; only the log rows are kept.
LANE_BATCH_BYTES = 1 << 30


def lane_bytes(m: mujoco.MjModel, steps: int) -> int:
    """Bytes one lane of ``steps`` physics steps holds while it runs: states, sensors, controls, references."""
    from coexos_id.physics.native import engine
    per_step = mujoco.mj_stateSize(m, engine.STATE_SPEC) + m.nsensordata + 2 * m.nu
    return 8 * steps * per_step


def lane_batches(sizes: Sequence[int], budget: int | None = None) -> list[list[int]]:
    """Consecutive groups of lane indices whose ``sizes`` (bytes) sum to at most ``budget``
    (default :data:`LANE_BATCH_BYTES`; a lane larger than the budget runs alone)."""
    budget = LANE_BATCH_BYTES if budget is None else budget
    out: list[list[int]] = []
    used = budget + 1
    for i, size in enumerate(sizes):
        if used + size > budget:
            out.append([])
            used = 0
        out[-1].append(i)
        used += size
    return out


def rollout_lanes(sim: Simulator, ps: Sequence[Params], conds: Sequence[Condition], q_refs, qd_refs,
                  cfg: SimConfig, nthread: int | None = None) -> list[Trajectory]:
    """Native rollouts of many lanes (parameter set, condition, references) in one ``mujoco.rollout``.

    ``q_refs[i]``, ``qd_refs[i]``: (T_i, 5) at the simulation rate, cut to a multiple of
    ``sim.substeps``; lanes of different lengths run as one call per length.  Every lane starts at
    the strapping pose of its ``q_ref[0]``.  Returns one NumPy :class:`Trajectory` per lane, in order.
    """
    return rollout_lanes_states(sim, ps, conds, q_refs, qd_refs, cfg, None, nthread)[0]


def rollout_lanes_from(sim: Simulator, ps: Sequence[Params], conds: Sequence[Condition], q_refs, qd_refs,
                       cfg: SimConfig, z0s, nthread: int | None = None) -> tuple[list[Trajectory], np.ndarray]:
    """:func:`rollout_lanes` from given start states, the native ``Simulator.rollout_from``.

    ``z0s[i]``: lane ``i``'s start in ``Simulator.pack_state`` packing (qpos, qvel, tissue state), or
    ``None`` for the strapping pose.  Returns the trajectories and ``z_ends`` (n, n_z): the packed
    state after each lane's last step.
    """
    trajs, zs = rollout_lanes_states(sim, ps, conds, q_refs, qd_refs, cfg, z0s, nthread)
    return trajs, np.stack([z[-1] for z in zs])


def rollout_lanes_states(sim: Simulator, ps: Sequence[Params], conds: Sequence[Condition], q_refs, qd_refs,
                         cfg: SimConfig, z0s=None, nthread: int | None = None):
    """The rollouts of :func:`rollout_lanes_from` (``z0s`` ``None``: every lane from its strapping pose),
    with the packed states at every log interval's start and after the last step: returns
    ``(trajectories, [(T_i / substeps + 1, n_z)])``.

    Lanes given the same ``Params`` and ``Condition`` objects share one model (written once).
    """
    from coexos_id.physics.native import engine
    n = len(ps)
    z0s = [None] * n if z0s is None else list(z0s)
    if not (len(conds) == len(q_refs) == len(qd_refs) == len(z0s) == n):
        raise ValueError(f"rollout_lanes: {n} parameter sets, {len(conds)} conditions, {len(q_refs)} and "
                         f"{len(qd_refs)} references, {len(z0s)} start states: one of each per lane")
    refs = [_cut(q, qd, sim.substeps) for q, qd in zip(q_refs, qd_refs)]
    pool = pool_for(sim)
    models = _lane_models(pool, sim, ps, conds, cfg)
    sl = engine.state_slices(models[0]) if n else {}
    trajs: list[Trajectory | None] = [None] * n
    zs: list[np.ndarray | None] = [None] * n
    same_length = [[i for i in range(n) if refs[i][0].shape[0] == length]
                   for length in sorted({q.shape[0] for q, _ in refs})]
    batches = [[group[j] for j in batch] for group in same_length
               for batch in lane_batches([lane_bytes(models[0], refs[i][0].shape[0]) for i in group])]
    for lanes in batches:
        z0 = _native_starts(sim, [models[i] for i in lanes], [refs[i][0][0] for i in lanes],
                            [z0s[i] for i in lanes], sl)
        ctrl = np.stack([engine.controls(*refs[i]) for i in lanes])
        threads = nthread or default_threads(len(lanes))
        states, sens = engine.rollout_batch([models[i] for i in lanes], z0, ctrl, nthread=threads,
                                            data=pool.datas(threads))
        for k, i in enumerate(lanes):
            trajs[i] = engine.trajectory_from(models[i], z0[k], states[k], sens[k], refs[i][0], sim.substeps)
            at = np.concatenate([z0[k, None], states[k, sim.substeps - 1::sim.substeps]])
            zs[i] = np.concatenate([at[:, sl["qpos"]], at[:, sl["qvel"]], at[:, sl["plugin"]]], axis=1)
    return trajs, zs


def _lane_models(pool: ModelPool, sim: Simulator, ps, conds, cfg: SimConfig) -> list[mujoco.MjModel]:
    """One pooled model per lane with its parameters written in; lanes of the same objects share one."""
    from coexos_id.physics.native import engine
    keys = [(id(p), id(c)) for p, c in zip(ps, conds)]
    first = {k: i for i, k in reversed(list(enumerate(keys)))}      # key -> its first lane
    models = dict(zip(first, pool.take(len(first))))
    for k, i in first.items():
        engine.write_native_params(models[k], ps[i], conds[i], cfg, sim.sex)
    return [models[k] for k in keys]


def _native_starts(sim: Simulator, models, q0s, z0s, sl: dict[str, slice]) -> np.ndarray:
    """(B, nstate) full-physics start states: the strapping pose at ``q0`` where ``z0`` is None (one per
    distinct ``q0``: the start depends on it only), else the packed state ``z0`` unpacked."""
    from coexos_id.physics.native import engine
    nq, nv = sl["qpos"].stop - sl["qpos"].start, sl["qvel"].stop - sl["qvel"].start
    out, poses = [], {}
    for m, q0, z in zip(models, q0s, z0s):
        if z is None:
            key = q0.tobytes()
            if key not in poses:
                poses[key] = engine.initial_state(m, sim.initial_qpos(q0, np))
            out.append(poses[key])
            continue
        z = np.asarray(z, float)
        if z.shape != (nq + nv + sl["plugin"].stop - sl["plugin"].start,):
            raise ValueError(f"a start state of shape {z.shape}: Simulator.pack_state packs {sim.state_size}")
        out.append(engine.initial_state(m, z[:nq], z[nq:nq + nv], z[nq + nv:]))
    return np.stack(out)


def _cut(q_ref, qd_ref, substeps: int):
    q_ref, qd_ref = np.asarray(q_ref, float), np.asarray(qd_ref, float)
    n = q_ref.shape[0] // substeps * substeps
    if n == 0:
        raise ValueError(f"a reference of {q_ref.shape[0]} steps is shorter than one log interval "
                         f"({substeps} steps)")
    return q_ref[:n], qd_ref[:n]


def rollout(sim: Simulator, p: Params, cond: Condition, q_ref, qd_ref, cfg: SimConfig,
            backend: str = "auto") -> Trajectory:
    """One trial on ``backend`` (:func:`resolve`); the trajectory's arrays are NumPy."""
    if resolve(backend) == "native":
        return rollout_lanes(sim, [p], [cond], [q_ref], [qd_ref], cfg, nthread=1)[0]
    import jax
    return jax.tree.map(np.asarray, _jitted_rollout(sim)(p, cond, q_ref, qd_ref, cfg))


_JITTED: dict[int, object] = {}


def _jitted_rollout(sim: Simulator):
    """One compiled MJX rollout per simulator object, for the life of the process."""
    import jax
    if id(sim) not in _JITTED:
        _JITTED[id(sim)] = (sim, jax.jit(sim.rollout))
    return _JITTED[id(sim)][1]
