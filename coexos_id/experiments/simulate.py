"""Simulating the paper's trials end to end: protocol -> rollout -> trial columns and summary figures.

Every function takes ``backend`` (:mod:`coexos_id.physics.backend`): ``"native"`` (the C plugin,
``mujoco.rollout`` on all cores, nothing to compile), ``"mjx"`` (compiled JAX) or ``"auto"`` (native
when JAX computes on the CPU).  They agree to about 1e-9 (``tests/test_native.py``).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Iterator, Sequence

import jax
import numpy as np

from coexos_id.data import trialio
from coexos_id.experiments import protocol
from coexos_id.model import names
from coexos_id.model.params import Params
from coexos_id.physics import backend as engines
from coexos_id.physics.forces import SimConfig, default_sim_config
from coexos_id.physics.sim import Simulator, Trajectory

# Host memory one native mujoco.rollout call may fill with its per-step states (trial_rollouts
# runs more lanes as several calls).
NATIVE_CALL_BYTES = 1 << 30


@functools.lru_cache(maxsize=8)
def simulator(side: str = "right", sex: str = "male", substeps: int = 10, timestep_s: float | None = None) -> Simulator:
    """One simulator per (side, sex, substeps, step); ``timestep_s`` None: the model's own (1 ms)."""
    return Simulator(side, sex, substeps, timestep=timestep_s)


@functools.lru_cache(maxsize=8)
def batched_rollout(side: str = "right", sex: str = "male", substeps: int = 10, timestep_s: float | None = None):
    """The MJX rollout vmapped over parameter sets (their leading axis), compiled once per (side, sex, substeps,
    step)."""
    return jax.jit(jax.vmap(simulator(side, sex, substeps, timestep_s).rollout, in_axes=(0, None, None, None, None)))


def simulate(spec: protocol.TrialSpec, p: Params, *, side: str = "right", sex: str = "male",
             substeps: int = 10, cfg: SimConfig | None = None,
             backend: str = "auto") -> tuple[Simulator, Trajectory, np.ndarray]:
    """Simulate one trial; returns the simulator, the trajectory (NumPy) and the phase of each sample."""
    sim = simulator(side, sex, substeps)
    q, qd, phase = protocol.reference(spec, sim.dt)
    traj = engines.rollout(sim, p, spec.condition(), q, qd, cfg or default_sim_config(), backend=backend)
    if not np.isfinite(traj.qpos).all():
        raise FloatingPointError("the simulation diverged (non-finite state); check the parameters "
                                 "(very stiff tissue or tiny masses need a smaller time step)")
    return sim, traj, phase[: traj.time_s.size * substeps: substeps]


def trial_rollouts(sim: Simulator, ps: Sequence[Params], specs: Sequence[protocol.TrialSpec],
                   cfg: SimConfig | None = None, *, backend: str = "auto", batch: str = "loop",
                   progress: Callable[[str], None] | None = None) -> Iterator[tuple[int, int, Trajectory]]:
    """Every trial ``specs[j]`` with every parameter set ``ps[i]``: yields ``(i, j, trajectory)`` (NumPy).

    ``native``: all pairs are lanes of ``mujoco.rollout`` calls on all cores (as many per call as
    :data:`NATIVE_CALL_BYTES` allows); ``mjx``: per trial, a loop over the parameter sets
    (``batch="loop"``, one compiled rollout) or one vmapped call (``"vmap"``, pays on accelerators).
    Trajectories are yielded as they come and not kept.
    """
    cfg = cfg or default_sim_config()
    progress = progress or (lambda line: None)
    refs = [protocol.reference(s, sim.dt)[:2] for s in specs]
    if engines.resolve(backend) == "native":
        yield from _native_rollouts(sim, ps, specs, refs, cfg, progress)
        return
    for j, (spec, (q, qd)) in enumerate(zip(specs, refs)):
        if batch == "vmap":
            t0 = time.perf_counter()
            stacked = jax.tree.map(lambda *x: np.stack(x), *ps)
            trajs = jax.tree.map(np.asarray, batched_rollout(sim.side, sim.sex, sim.substeps, sim.dt)(
                stacked, spec.condition(), q, qd, cfg))
            progress(f"  trial {j + 1}/{len(specs)}: {len(ps)} x {q.shape[0]} steps in "
                     f"{time.perf_counter() - t0:.1f} s (mjx, vmap)")
            for i in range(len(ps)):
                yield i, j, jax.tree.map(lambda a, i=i: a[i], trajs)
            continue
        for i, p in enumerate(ps):
            t0 = time.perf_counter()
            traj = engines.rollout(sim, p, spec.condition(), q, qd, cfg, backend="mjx")
            progress(f"  set {i + 1}/{len(ps)}, trial {j + 1}/{len(specs)}: {q.shape[0]} steps in "
                     f"{time.perf_counter() - t0:.1f} s (mjx)")
            yield i, j, traj


def _native_rollouts(sim, ps, specs, refs, cfg, progress) -> Iterator[tuple[int, int, Trajectory]]:
    """:func:`trial_rollouts` on the native engine: the (set, trial) lanes in calls of bounded memory."""
    import mujoco

    from coexos_id.physics.native import engine
    m = engines.pool_for(sim).template
    row = mujoco.mj_stateSize(m, engine.STATE_SPEC) + m.nsensordata + m.nq + m.nv + 17
    lanes = [(i, j) for i in range(len(ps)) for j in range(len(specs))]
    per_lane = 8 * row * max(q.shape[0] for q, _ in refs)
    step = max(engines.default_threads(len(lanes)), NATIVE_CALL_BYTES // per_lane)
    for start in range(0, len(lanes), step):
        group = lanes[start:start + step]
        t0 = time.perf_counter()
        trajs = engines.rollout_lanes(sim, [ps[i] for i, _ in group], [specs[j].condition() for _, j in group],
                                      [refs[j][0] for _, j in group], [refs[j][1] for _, j in group], cfg)
        steps = sum(refs[j][0].shape[0] for _, j in group)
        progress(f"  trials {start + 1}-{start + len(group)} of {len(lanes)}: {steps} steps in "
                 f"{time.perf_counter() - t0:.1f} s (native)")
        for (i, j), traj in zip(group, trajs):
            yield i, j, traj


def trial_columns(sim: Simulator, traj: Trajectory) -> dict[str, np.ndarray]:
    """Trajectory -> trial-file columns (see ``trialio``)."""
    cols = {trialio.TIME: traj.time_s}
    qa = traj.qpos[:, list(sim.idx.active_qpos)]
    qs = traj.qpos[:, list(sim.idx.slider_qpos)]
    for i, j in enumerate(names.ACTIVE_JOINTS):
        cols[f"angle_{j}_rad"] = qa[:, i]
        cols[f"torque_{j}_nm"] = traj.torque_sensor_nm[:, i]
        cols[f"ref_{j}_rad"] = traj.q_ref[:, i]
    for i, c in enumerate(("d1_m", "d2_m", "d3_m", "d4_m")):
        cols[c] = qs[:, i]
    for k, cuff in enumerate(names.CUFFS):
        for a, axis in enumerate("xyz"):
            cols[f"force_{cuff}_{axis}_n"] = traj.tissue_force_n[:, k, a]
    return cols


def trial_meta(spec: protocol.TrialSpec, sim: Simulator, **extra) -> dict:
    return {"experiment": spec.experiment, "plane_deg": spec.plane_deg, "elbow_deg": spec.elbow_deg,
            "locked": list(spec.locked), "strapped": list(spec.strapped),
            "sample_rate_hz": 1.0 / sim.log_dt, "side": sim.side, "protocol": dataclasses.asdict(spec), **extra}


@dataclasses.dataclass(frozen=True)
class Summary:
    d_max_mm: tuple[float, float, float]          # d1-d3 maxima over the 45-120-45 cycle
    d3_still_45_80_mm: float                      # P3 travel between 45 and 80 deg on the way up
    d3_hysteresis_mm: float                       # largest descent-minus-ascent gap of d3 at equal phi
    t2_peak_nm: float

    def lines(self) -> list[str]:
        return [f"d1/d2/d3 maximum: {self.d_max_mm[0]:.1f} / {self.d_max_mm[1]:.1f} / {self.d_max_mm[2]:.1f} mm",
                f"P3 travel 45-80 deg (ascent): {self.d3_still_45_80_mm:.1f} mm",
                f"d3 hysteresis (descent - ascent, max): {self.d3_hysteresis_mm:.1f} mm",
                f"peak |T2|: {self.t2_peak_nm:.2f} N*m"]


def p3_still_and_hysteresis_mm(phi_deg: np.ndarray, d3_mm: np.ndarray, phase: np.ndarray) -> tuple[float, float]:
    """Experiment I's P3 figures: travel on the ascent at 45-80 deg, and the largest lag of the
    descent over the ascent at equal elevation (50-115 deg) [mm]; NaN where a phase is missing."""
    up, down = phase == 3, phase == 5
    band = up & (phi_deg >= 45) & (phi_deg <= 80)
    still = float(np.ptp(d3_mm[band])) if band.any() else float("nan")
    hyst = float("nan")
    if up.sum() > 2 and down.sum() > 2:
        grid = np.linspace(50, 115, 27)
        ascent = np.interp(grid, phi_deg[up], d3_mm[up])
        order = np.argsort(phi_deg[down])
        hyst = float(np.max(np.interp(grid, phi_deg[down][order], d3_mm[down][order]) - ascent))
    return still, hyst


def summarize(sim: Simulator, traj: Trajectory, phase: np.ndarray) -> Summary:
    """Figures the paper reports, from one simulated trial (phases of ``protocol.elevation_profile``)."""
    phi = np.degrees(traj.qpos[:, sim.idx.active_qpos[1]])
    d = traj.qpos[:, list(sim.idx.slider_qpos)] * 1e3
    cycle = phase >= 3
    still, hyst = p3_still_and_hysteresis_mm(phi, d[:, 2], phase)
    return Summary(tuple(float(x) for x in d[cycle, :3].max(axis=0)), still, hyst,
                   float(np.abs(traj.torque_sensor_nm[cycle, 1]).max()))


def effective_r2_torque_nm(t2_loaded: np.ndarray, t2_unloaded: np.ndarray) -> np.ndarray:
    """Effective drive torque of R2 (paper §5): loaded minus unloaded torque at the same instant."""
    return t2_loaded - t2_unloaded


def r2_torque_reduction(p: Params, *, side: str = "right", sex: str = "male", backend: str = "auto",
                        **spec_kw) -> dict[str, float]:
    """Experiment IV: mean |effective T2| locked vs released over the 45-120-45 cycle, and the drop [%]."""
    specs = protocol.experiment_iv_set(**spec_kw)
    runs = {k: simulate(s, p, side=side, sex=sex, backend=backend) for k, s in specs.items()}
    t2 = {k: traj.torque_sensor_nm[:, 1] for k, (_, traj, _) in runs.items()}
    cycle = runs["locked"][2] >= 3
    mean_eff = {k: float(np.mean(np.abs(effective_r2_torque_nm(t2[k], t2["unloaded"])[cycle])))
                for k in ("locked", "released")}
    return {"effective_locked_nm": mean_eff["locked"], "effective_released_nm": mean_eff["released"],
            "reduction_percent": 100.0 * (1.0 - mean_eff["released"] / mean_eff["locked"])}
