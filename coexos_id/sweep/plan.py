"""What every chunk of a sweep shares, and how many samples a chunk may hold.

:class:`SweepInputs` holds the simulator, the base parameters and the experiments' references padded
to one length (built once per sweep, NumPy).  :func:`plan_chunks` turns the bytes one sample needs
into a chunk size that fits the devices' memory, and refuses, before anything is compiled, a sweep
that cannot fit.  The ``native`` backend (:mod:`coexos_id.sweep.native`) plans the same way with the
host's memory and its own per-sample figure (:func:`native_bytes_per_sample`), on one "device" (its
threads share one chunk).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np

from coexos_id.sweep.config import SweepConfig, SweepConfigError

# Per sample and experiment, an mjx.Data plus the step's temporaries: a
# multiple of the Data's size (CPU's compiled memory analysis shows ~1x on
# top of the trajectory; GPUs keep more temporaries alive -- the compiled
# program is checked again before it runs).
STATE_FACTOR = 4
# Default largest chunk per device (run.max_chunk_size overrides): the batch where the
# throughput levels off (benchmarks/sweep_throughput).
ACCELERATOR_CHUNK, CPU_CHUNK = 4096, 64
# The native engine's default largest chunk per thread: mujoco.rollout's throughput is flat beyond a
# few lanes per thread, and more only delays progress reports and resume points.
NATIVE_CHUNK_PER_THREAD = 16


@dataclasses.dataclass(frozen=True)
class SweepInputs:
    """Simulator and device-independent inputs of a sweep (NumPy; references padded to one length)."""
    cfg: SweepConfig
    sim: object
    base: object                  # Params
    sim_config: object            # physics.SimConfig
    conds: object                 # Condition with leading axis E
    q_ref: np.ndarray             # (E, T_steps, 5)
    qd_ref: np.ndarray
    phase: np.ndarray             # (E, T_log) int32, -1 on padding
    valid: np.ndarray             # (E, T_log) bool
    n_steps: tuple[int, ...]      # simulated steps of each experiment (without padding)
    backend: str = "mjx"          # resolved run.backend: "native" | "mjx"

    @property
    def steps_per_sample(self) -> int:
        """Simulation steps computed per sample (MJX: padding included, that is what the device runs;
        native: each experiment's own horizon)."""
        if self.backend == "native":
            return int(sum(self.n_steps))
        return int(self.q_ref.shape[0] * self.q_ref.shape[1])


def build_inputs(cfg: SweepConfig) -> SweepInputs:
    """Simulator, base parameters and the experiments' references, padded to the longest."""
    import jax

    from coexos_id.experiments import protocol
    from coexos_id.experiments import simulate as experiments
    from coexos_id.model import paramfile, params
    from coexos_id.physics import backend
    from coexos_id.physics import forces as physics
    sim = experiments.simulator(cfg.side, cfg.sex, cfg.substeps)
    base = paramfile.load(cfg.base_params) if cfg.base_params else params.default_params()
    refs = []
    for e in cfg.experiments:
        q, qd, ph = protocol.reference(e.spec(), sim.dt)
        n = len(q) if e.seconds is None else min(len(q), int(round(e.seconds / sim.dt)))
        n = n // sim.substeps * sim.substeps
        refs.append((q[:n], qd[:n], ph[:n]))
    t_steps = max(len(r[0]) for r in refs)
    t_log = t_steps // sim.substeps
    qs, qds, phases, valids = [], [], [], []
    for q, qd, ph in refs:
        pad = t_steps - len(q)
        qs.append(np.concatenate([q, np.repeat(q[-1:], pad, axis=0)]))       # hold the last pose
        qds.append(np.concatenate([qd, np.zeros((pad, 5))]))
        ph_log = ph[:: sim.substeps]
        n_log = len(ph_log)
        phases.append(np.concatenate([ph_log, -np.ones(t_log - n_log, int)]).astype(np.int32))
        valids.append(np.arange(t_log) < n_log)
    conds = [e.spec().condition() for e in cfg.experiments]
    conds = jax.tree.map(lambda *x: np.stack(x), *conds)
    return SweepInputs(cfg, sim, base, physics.default_sim_config(), conds, np.stack(qs), np.stack(qds),
                       np.stack(phases), np.stack(valids), tuple(len(r[0]) for r in refs),
                       backend.resolve(cfg.run.backend))


def inputs_digest(inputs: SweepInputs) -> str:
    """Digest of the numeric inputs beyond the design: base parameters (a file may change), references."""
    import hashlib

    import jax

    from coexos_id.model import params
    h = hashlib.sha256(json.dumps(params.to_flat(inputs.base), sort_keys=True).encode())
    for x in [inputs.q_ref, inputs.qd_ref, inputs.phase, inputs.valid,
              *jax.tree.leaves(inputs.conds), *jax.tree.leaves(inputs.sim_config)]:
        h.update(np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes())
    return h.hexdigest()


def bytes_per_sample(inputs: SweepInputs) -> int:
    """Estimated device bytes one sample needs inside the compiled program (native: :func:`native_bytes_per_sample`).

    The rollout's logged trajectory (``lax.scan`` stacks it: T_log rows of
    qpos, qvel, q_ref, torques, tissue forces) dominates for long trials; the
    simulation state (``mjx.Data``) and its temporaries for short ones; the
    outputs are counted twice (one chunk in flight while the last is fetched).
    """
    import jax
    from mujoco import mjx

    from coexos_id.sweep.metrics import TRAJECTORY_WIDTH, metric_names
    if inputs.backend == "native":
        return native_bytes_per_sample(inputs)
    cfg, sim = inputs.cfg, inputs.sim
    isz = 8 if cfg.run.x64 else 4
    n_exp, t_log = inputs.phase.shape
    row = sim.mj.nq + sim.mj.nv + 5 + 5 + 6 + 1
    data = sum(math.prod(x.shape) * isz for x in jax.tree.leaves(jax.eval_shape(mjx.make_data, sim.mx)))
    per_exp = t_log * row * isz + STATE_FACTOR * data + 2 * len(metric_names(cfg.metrics)) * isz
    if cfg.trajectories:
        per_exp += 2 * math.ceil(t_log / cfg.trajectory_every) * TRAJECTORY_WIDTH * isz
    return int(n_exp * per_exp)


def native_bytes_per_sample(inputs: SweepInputs) -> int:
    """Estimated host bytes one sample needs on the native engine (float64, one lane per experiment).

    ``mujoco.rollout`` returns the state and the sensor data after *every* step (not only the logged
    ones), which dominates; then each lane's model copy, its sampled trajectory (padded to the
    common length) and, with ``output.trajectories``, the stored part, counted twice (one chunk is
    written while the next computes).
    """
    import mujoco

    from coexos_id.physics import backend
    from coexos_id.physics.native import engine
    from coexos_id.sweep.metrics import TRAJECTORY_WIDTH
    m = backend.pool_for(inputs.sim).template
    nstate = mujoco.mj_stateSize(m, engine.STATE_SPEC)
    n_exp, t_log = inputs.phase.shape
    row = inputs.sim.mj.nq + inputs.sim.mj.nv + 5 + 5 + 6 + 1
    per_lane = [8 * (n * (nstate + m.nsensordata) + t_log * row) + MODEL_BYTES for n in inputs.n_steps]
    out = sum(per_lane)
    if inputs.cfg.trajectories:
        out += 2 * n_exp * math.ceil(t_log / inputs.cfg.trajectory_every) * TRAJECTORY_WIDTH * 8
    return int(out)


# Host bytes of one native model copy, rounded up (the scene's MjModel with the plugin: 0.16 MiB measured).
MODEL_BYTES = 256 * 1024


def free_device_memory(device, n_host_devices: int) -> tuple[int, str]:
    """Free memory of one device [bytes] and where the figure comes from.

    Accelerators report it (``memory_stats``); CPU devices (and ``device=None``: the host) share the
    host's available memory (``/proc/meminfo``), split between them.
    """
    stats = None
    try:
        stats = None if device is None else device.memory_stats()
    except Exception:       # some backends raise instead of returning None
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0)), f"{device.platform} memory_stats"
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except OSError:
        pass
    if avail is None:
        avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    source = "host memory available" if device is None else "host memory available / CPU devices"
    return int(avail // max(n_host_devices, 1)), source


@dataclasses.dataclass(frozen=True)
class Plan:
    n_samples: int
    chunk_size: int               # samples per chunk (all devices), the last chunk padded to it
    n_devices: int
    bytes_per_sample: int
    usable_bytes_per_device: int
    memory_source: str

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.n_samples / self.chunk_size)

    @property
    def padded_chunk(self) -> int:
        return math.ceil(self.chunk_size / self.n_devices) * self.n_devices

    @property
    def per_device(self) -> int:
        return self.padded_chunk // self.n_devices

    def chunk_rows(self, k: int) -> range:
        return range(k * self.chunk_size, min((k + 1) * self.chunk_size, self.n_samples))


def gib(b: float) -> str:
    """Bytes as GiB for messages (``'1.5 GiB'``)."""
    return f"{b / 2**30:.3g} GiB"


def plan_chunks(inputs: SweepInputs, n_samples: int, devices, chunk_size: int | None = None,
                key: str = "run.chunk_size") -> Plan:
    """Chunk size for ``n_samples`` on ``devices``; :class:`SweepConfigError` if it cannot fit.

    The native backend ignores ``devices``: one chunk runs on the host's threads (``n_devices = 1``).
    """
    run = inputs.cfg.run
    native = inputs.backend == "native"
    nd = 1 if native else len(devices)
    bps = bytes_per_sample(inputs)
    free, source = _free_memory(inputs, devices)
    usable = int(free * run.memory_fraction)
    src = inputs.cfg.source
    where = "host" if native else "device"
    if bps > usable:
        raise SweepConfigError(
            f"{src}: one sample needs about {gib(bps)} of {where} memory but {gib(usable)} is usable "
            f"({run.memory_fraction:g} x {gib(free)} free, {source}); shorten experiments[*].seconds, raise "
            f"sweep.substeps, or turn off output.trajectories")
    max_per_dev = usable // bps
    chunk_size = chunk_size if chunk_size is not None else run.chunk_size
    if chunk_size is not None:
        per_dev = math.ceil(chunk_size / nd)
        if per_dev > max_per_dev:
            raise SweepConfigError(
                f"{src}: {key} = {chunk_size} needs about {gib(per_dev * bps)} per {where} "
                f"({per_dev} samples x {gib(bps)}) but {gib(usable)} is usable ({run.memory_fraction:g} x "
                f"{gib(free)} free, {source}); use at most {max_per_dev * nd} (or \"auto\")")
    else:
        # Per-device batches past a few thousand (GPU) or a few dozen (CPU) gain little speed
        # and lose progress reports and resume granularity.
        cap = run.max_chunk_size or _default_cap(inputs, devices)
        per_dev = min(max_per_dev, max(cap // nd, 1), math.ceil(n_samples / nd))
        n_chunks = math.ceil(n_samples / (per_dev * nd))
        per_dev = math.ceil(math.ceil(n_samples / n_chunks) / nd)          # balance: least padding
        chunk_size = per_dev * nd
    return Plan(n_samples, int(chunk_size), nd, bps, usable, source)


def _free_memory(inputs: SweepInputs, devices) -> tuple[int, str]:
    """Memory a chunk may take per device (native: of the host) and where the figure comes from."""
    run = inputs.cfg.run
    if run.memory_limit_bytes:
        return run.memory_limit_bytes, "run.memory_limit_gb"
    if inputs.backend == "native":
        return free_device_memory(None, 1)
    local = [d for d in devices if d.process_index == devices[0].process_index]
    host = sum(d.platform == "cpu" for d in local) or 1
    return free_device_memory(devices[0], host)


def _default_cap(inputs: SweepInputs, devices) -> int:
    """The largest chunk when ``run.max_chunk_size`` is not set (samples, all devices together)."""
    if inputs.backend == "native":
        from coexos_id.physics import backend
        return NATIVE_CHUNK_PER_THREAD * backend.default_threads(1 << 30)
    return len(devices) * (CPU_CHUNK if devices[0].platform == "cpu" else ACCELERATOR_CHUNK)
