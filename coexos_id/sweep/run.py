"""Parameter sweeps: many trials at once, vectorised, sharded over every device, resumable.

Layers::

    sweep_config (TOML -> checked SweepConfig, sampling design)      pure Python, no JAX
    Problem      (simulator, base parameters, padded references)     built once per sweep
    plan         (bytes per sample -> chunk size; refuses what cannot fit)   before any compile
    program      (jit(shard_map(vmap_samples(vmap_experiments(rollout -> metrics)))))
    run_sweep    (chunks -> Parquet parts -> one table; optional zarr trajectories)

**Execution.**  A chunk is a fixed number of samples; its leading axis is
sharded over a 1-D ``Mesh`` of the devices (``jax.sharding``, axis
``"sample"``) with ``jax.shard_map``, so every device runs the same vmapped
rollout on its slice with no communication.  The last chunk is padded (with
copies of its last sample) to the same shape, so one compiled program serves
every chunk; the padding rows are dropped.  The next chunk is dispatched
before the previous one's results are written, so the host's I/O overlaps the
device's work.

**Files** (``DIR/``)::

    manifest.json         what the sweep is (config digest, chunk size, sample count); written first
    config.toml           the configuration as given
    parts/chunk-NNNNNN.parquet   one per finished chunk, written to a temporary name and renamed
    trajectories.zarr/    optional: d_m, angle_rad, torque_nm, tissue_force_n (sample, experiment, time, ...)
    results.parquet       the final table (atomic rename), after which ``parts/`` is removed

A killed sweep leaves only whole part files (a rename is atomic), so
``--resume`` recomputes exactly the chunks without one; the chunk size comes
from the manifest, so chunk contents and hence the results are identical.
Trajectories of a chunk are written before its part file, so a part's
existence implies its trajectories are complete.

**Several hosts** (not tested here): start one process per host with the
same command and ``--distributed``, which calls ``jax.distributed.initialize()``
(coordinator, process count and id from the cluster environment -- SLURM,
Open MPI, Kubernetes, Cloud TPU -- or from ``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``).  Every process then sees all
global devices in ``jax.devices()``, builds the same design from the seed,
feeds its own devices' slices (``jax.make_array_from_callback``), and the
results are gathered with ``multihost_utils.process_allgather``; only process 0
writes, into ``DIR`` on a filesystem every host can read (resume needs it).
The coordinator listens on the address you give it: keep it on a private
network.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from coexos_id.sweep.config import (  # noqa: F401
    SweepConfig,
    SweepConfigError,
    design,
    load_config,
    n_total,
)

FORMAT = "coexos-id/sweep"
FORMAT_VERSION = 1
META_KEY = b"coexos-id"
MANIFEST, RESULTS, PARTS, TRAJECTORIES, CONFIG_COPY = (
    "manifest.json", "results.parquet", "parts", "trajectories.zarr", "config.toml")
OUR_FILES = (MANIFEST, RESULTS, PARTS, TRAJECTORIES, CONFIG_COPY)
SAMPLE = "sample"

# Per sample and experiment, an mjx.Data plus the step's temporaries: a
# multiple of the Data's size (CPU's compiled memory analysis shows ~1x on
# top of the trajectory; GPUs keep more temporaries alive -- the compiled
# program is checked again before it runs).
STATE_FACTOR = 4
# Default largest chunk per device (run.max_chunk_size overrides): the batch where the
# throughput levels off (benchmarks/sweep_throughput).
ACCELERATOR_CHUNK, CPU_CHUNK = 4096, 64


# What the numbers depend on besides the configuration: the model, the physics and the
# library versions.  A resume refuses to mix results of different code.
_CODE_FILES = ("model/names.py", "model/params.py", "model/anthropometry.py", "model/kinematics.py",
               "model/build.py", "physics/forcelaws.py", "physics/forces.py", "physics/sim.py",
               "experiments/protocol.py", "sweep/metrics.py")


def _code_text(path: Path) -> str:
    """A module's syntax tree without docstrings: edits of comments and documentation do not count."""
    import ast
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, include_attributes=False)


def code_digest() -> str:
    """Digest of the code and models that compute a sweep's numbers, and of the library versions."""
    import hashlib
    from importlib import metadata
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parents[1]
    for name in _CODE_FILES:
        h.update(name.encode() + _code_text(pkg / name).encode())
    for xml in sorted((pkg.parent / "models").glob("*.xml")):
        h.update(xml.name.encode() + xml.read_bytes())
    for dist in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            h.update(f"{dist}={metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            pass
    return h.hexdigest()


def inputs_digest(problem: "Problem") -> str:
    """Digest of the numeric inputs beyond the design: base parameters (a file may change), references."""
    import hashlib

    import jax

    from coexos_id.model import params as params_lib
    h = hashlib.sha256(json.dumps(params_lib.to_flat(problem.base), sort_keys=True).encode())
    for x in [problem.q_ref, problem.qd_ref, problem.phase, problem.valid,
              *jax.tree.leaves(problem.conds), *jax.tree.leaves(problem.sim_config)]:
        h.update(np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------
# The problem: what every chunk shares

@dataclasses.dataclass(frozen=True)
class Problem:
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

    @property
    def steps_per_sample(self) -> int:
        """Simulation steps computed per sample (padding included: that is what the device runs)."""
        return int(self.q_ref.shape[0] * self.q_ref.shape[1])


def build_problem(cfg: SweepConfig) -> Problem:
    """Simulator, base parameters and the experiments' references, padded to the longest."""
    import jax

    from coexos_id.experiments import protocol
    from coexos_id.experiments import simulate as experiments
    from coexos_id.model import params as params_lib
    from coexos_id.physics import forces as physics
    sim = experiments.simulator(cfg.side, cfg.sex, cfg.substeps)
    base = params_lib.load(cfg.base_params) if cfg.base_params else params_lib.default_params()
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
    return Problem(cfg, sim, base, physics.default_sim_config(), conds, np.stack(qs), np.stack(qds),
                   np.stack(phases), np.stack(valids), tuple(len(r[0]) for r in refs))


# ---------------------------------------------------------------------------
# Memory

def bytes_per_sample(problem: Problem) -> int:
    """Estimated device bytes one sample needs inside the compiled program.

    The rollout's logged trajectory (``lax.scan`` stacks it: T_log rows of
    qpos, qvel, q_ref, torques, tissue forces) dominates for long trials; the
    simulation state (``mjx.Data``) and its temporaries for short ones; the
    outputs are counted twice (one chunk in flight while the last is fetched).
    """
    import jax
    from mujoco import mjx

    from coexos_id.sweep.metrics import TRAJECTORY_WIDTH, metric_names
    cfg, sim = problem.cfg, problem.sim
    isz = 8 if cfg.run.x64 else 4
    n_exp, t_log = problem.phase.shape
    row = sim.mj.nq + sim.mj.nv + 5 + 5 + 6 + 1
    data = sum(math.prod(x.shape) * isz for x in jax.tree.leaves(jax.eval_shape(mjx.make_data, sim.mx)))
    per_exp = t_log * row * isz + STATE_FACTOR * data + 2 * len(metric_names(cfg.metrics)) * isz
    if cfg.trajectories:
        per_exp += 2 * math.ceil(t_log / cfg.trajectory_every) * TRAJECTORY_WIDTH * isz
    return int(n_exp * per_exp)


def free_device_memory(device, n_host_devices: int) -> tuple[int, str]:
    """Free memory of one device [bytes] and where the figure comes from.

    Accelerators report it (``memory_stats``); CPU devices share the host's
    available memory (``/proc/meminfo``), split between them.
    """
    stats = None
    try:
        stats = device.memory_stats()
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
    return int(avail // max(n_host_devices, 1)), "host memory available / CPU devices"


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


def _gb(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


def plan(problem: Problem, n_samples: int, devices, chunk_size: int | None = None,
         key: str = "run.chunk_size") -> Plan:
    """Chunk size for ``n_samples`` on ``devices``; :class:`SweepConfigError` if it cannot fit."""
    run = problem.cfg.run
    nd = len(devices)
    bps = bytes_per_sample(problem)
    if run.memory_limit_bytes:
        free, source = run.memory_limit_bytes, "run.memory_limit_gb"
    else:
        local = [d for d in devices if d.process_index == devices[0].process_index]
        host = sum(d.platform == "cpu" for d in local) or 1
        free, source = free_device_memory(devices[0], host)
    usable = int(free * run.memory_fraction)
    src = problem.cfg.source
    if bps > usable:
        raise SweepConfigError(
            f"{src}: one sample needs about {_gb(bps)} of device memory but {_gb(usable)} is usable "
            f"({run.memory_fraction:g} x {_gb(free)} free, {source}); shorten experiments[*].seconds, raise "
            f"sweep.substeps, or turn off output.trajectories")
    max_per_dev = usable // bps
    chunk_size = chunk_size if chunk_size is not None else run.chunk_size
    if chunk_size is not None:
        per_dev = math.ceil(chunk_size / nd)
        if per_dev > max_per_dev:
            raise SweepConfigError(
                f"{src}: {key} = {chunk_size} needs about {_gb(per_dev * bps)} per device "
                f"({per_dev} samples x {_gb(bps)}) but {_gb(usable)} is usable ({run.memory_fraction:g} x "
                f"{_gb(free)} free, {source}); use at most {max_per_dev * nd} (or \"auto\")")
    else:
        # Per-device batches past a few thousand (GPU) or a few dozen (CPU) gain little speed
        # and lose progress reports and resume granularity.
        cap = run.max_chunk_size or nd * (CPU_CHUNK if devices[0].platform == "cpu" else ACCELERATOR_CHUNK)
        per_dev = min(max_per_dev, max(cap // nd, 1), math.ceil(n_samples / nd))
        n_chunks = math.ceil(n_samples / (per_dev * nd))
        per_dev = math.ceil(math.ceil(n_samples / n_chunks) / nd)          # balance: least padding
        chunk_size = per_dev * nd
    return Plan(n_samples, int(chunk_size), nd, bps, usable, source)


# ---------------------------------------------------------------------------
# The compiled program

@functools.lru_cache(maxsize=16)
def _program(sim, names: tuple[str, ...], lay, keep_traj: bool, every: int, device_ids: tuple[int, ...]):
    """jit(shard_map(vmap over samples(vmap over experiments(rollout -> metrics)))) on a 1-D mesh."""
    import jax
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    from coexos_id.model import params as params_lib
    from coexos_id.sweep.metrics import trajectory_record, trial_metrics

    by_id = {d.id: d for d in jax.devices()}
    mesh = Mesh(np.array([by_id[i] for i in device_ids]), ("sample",))
    # The base parameters travel as one flat vector, a runtime input (one program
    # serves every base file); every scalar of a fixed template is replaced by it.
    template = params_lib.default_params()
    all_names = params_lib.flat_names(template)
    swept = np.array([all_names.index(n) for n in names])

    def one(values, base, cond, q, qd, phase, valid, window, simcfg):
        p = params_lib.with_values(template, all_names, base.at[swept].set(values))
        traj = sim.rollout(p, cond, q, qd, simcfg)
        m = trial_metrics(traj, phase, valid, window, lay)
        return (m, trajectory_record(traj, lay, every)) if keep_traj else (m,)

    per_exp = jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, 0, None, None))
    per_sample = jax.vmap(per_exp, in_axes=(0,) + (None,) * 8)
    # No collectives inside: each device runs the vmapped program on its slice.  The
    # varying-axis check is off because MJX's scans start from replicated carries.
    f = jax.shard_map(per_sample, mesh=mesh, in_specs=(P("sample"),) + (P(),) * 8, out_specs=P("sample"),
                      check_vma=False)
    return jax.jit(f), mesh


def _global(x, sharding):
    """A (possibly multi-host) global array from a host array every process holds whole."""
    import jax
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _to_host(tree):
    import jax
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, jax.device_get(tree))


@dataclasses.dataclass
class Executor:
    """A compiled chunk program and the replicated inputs, on a mesh of devices."""
    problem: Problem
    plan: Plan
    compiled: object
    consts: tuple
    values_sharding: object
    dtype: object
    compiled_bytes: int | None

    def dispatch(self, values: np.ndarray):
        """Start one chunk (values (padded_chunk, P)); returns device arrays (asynchronous)."""
        return self.compiled(_global(values.astype(self.dtype), self.values_sharding), *self.consts)


_COMPILED: dict = {}


def make_executor(problem: Problem, pl: Plan, devices, chunk_key: str = "run.chunk_size") -> Executor:
    """Compile the chunk program once (cached per process) and check its memory before anything runs."""
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from coexos_id.sweep.metrics import MetricLayout
    cfg = problem.cfg
    lay = MetricLayout.of(problem.sim, cfg.metrics)
    ids = tuple(d.id for d in devices)
    fn, mesh = _program(problem.sim, cfg.names, lay, cfg.trajectories, cfg.trajectory_every, ids)
    rep, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("sample"))
    dtype = jax.dtypes.canonicalize_dtype(np.float64)          # float64 under x64, else float32
    as_f = lambda x: np.asarray(x, dtype=dtype)
    from coexos_id.model import params as params_lib
    base_flat = np.array(list(params_lib.to_flat(problem.base).values()))
    consts = (_global(as_f(base_flat), rep),
              jax.tree.map(lambda x: _global(as_f(x), rep), problem.conds),
              _global(as_f(problem.q_ref), rep), _global(as_f(problem.qd_ref), rep),
              _global(problem.phase, rep), _global(problem.valid, rep),
              _global(np.asarray(cfg.window_phases, np.int32), rep),
              jax.tree.map(lambda x: _global(as_f(x), rep), problem.sim_config))
    values_shape = jax.ShapeDtypeStruct((pl.padded_chunk, len(cfg.names)), dtype, sharding=shard)
    key = (problem.sim, cfg.names, lay, cfg.trajectories, cfg.trajectory_every, ids, pl.padded_chunk,
           problem.q_ref.shape, str(dtype))
    if key not in _COMPILED:
        compiled = fn.lower(values_shape, *consts).compile()
        need = None
        try:
            ma = compiled.memory_analysis()
            if ma is not None:
                need = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
        except Exception:      # not every backend reports it
            need = None
        _COMPILED[key] = (compiled, need)
    compiled, need = _COMPILED[key]
    if need is not None and need > pl.usable_bytes_per_device:
        fits = int(pl.per_device * pl.usable_bytes_per_device / need) * pl.n_devices
        raise ProgramTooLarge(
            f"{cfg.source}: {chunk_key} = {pl.chunk_size}: the compiled program needs {_gb(need)} per device, "
            f"more than the {_gb(pl.usable_bytes_per_device)} usable; use a chunk of at most {max(fits, 1)}", fits)
    return Executor(problem, pl, compiled, consts, shard, dtype, need)


class ProgramTooLarge(SweepConfigError):
    """The compiled chunk program needs more memory than the device has; ``fits`` is a chunk size that would."""

    def __init__(self, msg: str, fits: int):
        super().__init__(msg)
        self.fits = fits


# ---------------------------------------------------------------------------
# Files

def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()      # what open() would give (mkstemp makes 0600)


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Write through ``write(tmp)`` to a temporary file beside ``path``, fsync, rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp)
    try:
        write(tmp)
        os.chmod(tmp, _FILE_MODE)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_json(path: Path, doc: dict) -> None:
    _write_atomic(path, lambda t: t.write_text(json.dumps(doc, indent=2) + "\n"))


def columns_of(cfg: SweepConfig) -> list[str]:
    from coexos_id.sweep.metrics import metric_names
    return [SAMPLE, *cfg.names] + [f"{lab}.{m}" for lab in cfg.labels for m in metric_names(cfg.metrics)]


def units_of(cfg: SweepConfig) -> dict[str, str]:
    """Column -> unit (the suffix spelled out; '' for flags and the index)."""
    from coexos_id.model import params as params_lib
    suffix = {"_m_rad": "m*rad", "_nm": "N*m", "_n": "N", "_m": "m", "_rad": "rad", "_s": "s"}
    out = {}
    for c in columns_of(cfg):
        if c in cfg.names:
            out[c] = params_lib.unit_of(c)
            continue
        out[c] = next((u for s, u in suffix.items() if c.endswith(s)), "")
    return out


def _chunk_table(cfg: SweepConfig, rows: range, values: np.ndarray, metrics: np.ndarray, digest: str):
    """Rows of one chunk -> a pyarrow Table (metrics (n, E, M))."""
    import pyarrow as pa

    from coexos_id.sweep.metrics import metric_names
    mnames = metric_names(cfg.metrics)
    cols = {SAMPLE: pa.array(np.arange(rows.start, rows.stop, dtype=np.int64))}
    for j, n in enumerate(cfg.names):
        cols[n] = pa.array(values[:, j].astype(np.float64))
    for e, lab in enumerate(cfg.labels):
        for k, m in enumerate(mnames):
            x = metrics[:, e, k].astype(np.float64)
            cols[f"{lab}.{m}"] = pa.array(x > 0.5) if m == "diverged" else pa.array(x)
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "digest": digest, "rows": [rows.start, rows.stop]}
    return pa.table(cols, metadata={META_KEY: json.dumps(meta).encode()})


def _part_path(out: Path, k: int) -> Path:
    return out / PARTS / f"chunk-{k:06d}.parquet"


def _part_ok(path: Path, rows: range, values: np.ndarray, cfg: SweepConfig, digest: str) -> bool:
    """A finished part matches this sweep (digest, rows, and the design's values exactly)."""
    import pyarrow.parquet as pq
    try:
        t = pq.read_table(path)
        meta = json.loads(t.schema.metadata[META_KEY])
    except Exception:
        return False
    if meta.get("digest") != digest or t.num_rows != len(rows) or t.column_names != columns_of(cfg):
        return False
    if not np.array_equal(t.column(SAMPLE).to_numpy(), np.arange(rows.start, rows.stop)):
        return False
    got = np.stack([t.column(n).to_numpy() for n in cfg.names], axis=1)
    return bool(np.array_equal(got, values))


def read_results(path: str | Path):
    """The results table of a finished sweep (``DIR`` or ``DIR/results.parquet``) and its metadata."""
    import pyarrow.parquet as pq
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS
    if not path.exists():
        hint = " (the sweep has not finished: run it again with --resume)" if (path.parent / MANIFEST).exists() else ""
        raise SweepConfigError(f"{path}: no sweep results{hint}")
    try:
        t = pq.read_table(path)
        meta = json.loads(t.schema.metadata[META_KEY])
    except Exception as e:
        raise SweepConfigError(f"{path}: not a sweep results table ({e})") from None
    if meta.get("format") != FORMAT:
        raise SweepConfigError(f"{path}: not a sweep results table (format {meta.get('format')!r})")
    return t, meta


def _open_trajectories(out: Path, cfg: SweepConfig, problem: Problem, pl: Plan, create: bool):
    import zarr

    from coexos_id.sweep.metrics import TRAJECTORY_FIELDS
    path = out / TRAJECTORIES
    n_exp, t_log = problem.phase.shape
    every = cfg.trajectory_every
    t_out = math.ceil(t_log / every)
    tail = {"d_m": (4,), "angle_rad": (5,), "torque_nm": (5,), "tissue_force_n": (2, 3)}
    if not create and path.exists():
        return zarr.open_group(str(path), mode="r+")
    g = zarr.open_group(str(path), mode="w")
    dtype = "float64" if cfg.run.x64 else "float32"
    for name, extra in tail.items():
        g.create_array(name, shape=(pl.n_samples, n_exp, t_out) + extra,
                       chunks=(pl.chunk_size, n_exp, t_out) + extra, dtype=dtype, fill_value=np.nan,
                       dimension_names=("sample", "experiment") + TRAJECTORY_FIELDS[name])
    time_s = np.arange(t_log)[::every] * problem.sim.log_dt
    g.create_array("time_s", data=time_s, chunks=time_s.shape)
    g.create_array("phase", data=problem.phase[:, ::every].astype(np.int32), chunks=(n_exp, t_out))
    g.create_array("valid", data=problem.valid[:, ::every], chunks=(n_exp, t_out))
    g.attrs.update({"format": FORMAT + "/trajectories", "experiments": list(cfg.labels),
                    "parameters": list(cfg.names), "units": {"d_m": "m", "angle_rad": "rad", "torque_nm": "N*m",
                                                             "tissue_force_n": "N", "time_s": "s"},
                    "slider": ["P1", "P2", "P3", "P4"], "joint": ["R1", "R2", "R3", "R4", "R5"],
                    "cuff": ["upper_arm", "forearm"], "axis": ["x", "y", "z"],
                    "note": "sample k's parameters are row k of results.parquet; NaN where not yet written"})
    return g


# ---------------------------------------------------------------------------
# Progress

class Progress:
    """A tqdm bar on a terminal (samples/s), plain log lines otherwise."""

    def __init__(self, total: int, done: int, steps_per_sample: int, n_chunks: int, stream=None,
                 bar: bool | None = None):
        self.stream = stream or sys.stderr
        self.total, self.done, self.steps, self.n_chunks = total, done, steps_per_sample, n_chunks
        self.bar = None
        self.t0 = time.perf_counter()
        self.new = 0
        if (self.stream.isatty() if bar is None else bar):
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, unit="sample", file=self.stream, dynamic_ncols=True,
                            desc="sweep", smoothing=0.3)

    def update(self, k: int, n: int) -> None:
        self.done += n
        self.new += n
        dt = max(time.perf_counter() - self.t0, 1e-9)
        rate = self.new / dt
        if self.bar is not None:
            self.bar.set_postfix_str(f"{rate * self.steps:,.0f} steps/s", refresh=False)
            self.bar.update(n)
        else:
            print(f"sweep: chunk {k + 1}/{self.n_chunks} done, {self.done}/{self.total} samples, "
                  f"{rate:,.1f} samples/s ({rate * self.steps:,.0f} steps/s)", file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ---------------------------------------------------------------------------
# The driver

@dataclasses.dataclass(frozen=True)
class SweepResult:
    table: Path
    computed_chunks: tuple[int, ...]
    skipped_chunks: tuple[int, ...]
    plan: Plan
    seconds: float              # wall time of the chunks computed here (compile excluded)
    compiled_bytes: int | None

    @property
    def samples_per_s(self) -> float:
        n = sum(len(self.plan.chunk_rows(k)) for k in self.computed_chunks)
        return n / self.seconds if self.seconds > 0 else float("nan")


def _clear(out: Path) -> None:
    for name in OUR_FILES:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    for name in OUR_FILES:
        for p in out.glob(f".{name}.*.tmp"):
            p.unlink()


def run_sweep(cfg: SweepConfig, out: str | Path, *, mode: str = "new", devices=None,
              chunk_size: int | None = None, progress: bool | None = None,
              on_chunk: Callable[[int], None] | None = None, stream=None) -> SweepResult:
    """Run (or resume) a sweep into ``out``.

    ``mode``: ``"new"`` refuses a directory holding a sweep, ``"overwrite"`` deletes
    that sweep's files first, ``"resume"`` continues it (or starts one if there is
    none).  ``devices``: the devices to shard over (default ``jax.devices()``).
    ``chunk_size`` overrides ``run.chunk_size`` for a new sweep.  ``progress``:
    force the bar on/off (default: on a terminal).  ``on_chunk(k)`` is called
    after chunk ``k``'s files are in place.
    """
    import jax
    if mode not in ("new", "overwrite", "resume"):
        raise ValueError(f"mode must be new, overwrite or resume, got {mode!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepConfigError(f"{out}: exists and is not a directory")
    if bool(jax.config.jax_enable_x64) != cfg.run.x64:
        raise SweepConfigError(
            f"{cfg.source}: run.x64 = {str(cfg.run.x64).lower()} but JAX runs in "
            f"{'float64' if jax.config.jax_enable_x64 else 'float32'}; call "
            f"coexos_id.jaxsetup.configure(x64={cfg.run.x64}) before JAX is used (the CLI does)")
    writer = jax.process_index() == 0
    devices = list(jax.devices() if devices is None else devices)
    digest = cfg.digest()
    have = (out / MANIFEST).exists() or (out / RESULTS).exists()
    if mode == "new" and have:
        raise FileExistsError(f"{out} holds a sweep; pass --resume to continue it or --overwrite to start again")
    if mode == "overwrite" and writer:
        _clear(out)
        have = False
    resume = mode == "resume" and (out / MANIFEST).exists()
    if resume:
        try:
            manifest = json.loads((out / MANIFEST).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SweepConfigError(f"{out / MANIFEST}: unreadable ({e}); start again with --overwrite") from None
        if manifest.get("format") != FORMAT or manifest.get("digest") != digest:
            raise SweepConfigError(
                f"{out}: --resume: {cfg.source} is not the configuration this sweep was started with "
                f"(parameters, design, experiments, metrics or precision differ); resume with the original "
                f"({out / CONFIG_COPY}) or start again with --overwrite")
        if manifest.get("code") != code_digest():
            raise SweepConfigError(
                f"{out}: --resume: the model, physics or library versions changed since this sweep started, "
                f"so finished and new chunks would not agree; start again with --overwrite")
        chunk_size = int(manifest["chunk_size"])
        if (out / RESULTS).exists():
            try:
                t, _ = read_results(out)
                if t.num_rows == manifest["n_samples"]:
                    if writer and (out / PARTS).exists():
                        shutil.rmtree(out / PARTS)
                    pl = Plan(t.num_rows, chunk_size, len(devices), 0, 0, "")
                    return SweepResult(out / RESULTS, (), tuple(range(pl.n_chunks)), pl, 0.0, None)
            except SweepConfigError:
                pass

    values_all = design(cfg)
    n = len(values_all)
    problem = build_problem(cfg)
    inputs = inputs_digest(problem)
    if resume and manifest.get("inputs") != inputs:
        raise SweepConfigError(
            f"{out}: --resume: the base parameters ({cfg.base_params or 'defaults'}) or the simulation inputs "
            f"changed since this sweep started; restore them or start again with --overwrite")
    fixed = chunk_size is not None or cfg.run.chunk_size is not None
    key = ("chunk size (from the manifest)" if resume else
           "--chunk-size" if chunk_size is not None else "run.chunk_size")
    for attempt in range(3):
        pl = plan(problem, n, devices, chunk_size, key=key)
        try:
            ex = make_executor(problem, pl, devices, key)
            break
        except ProgramTooLarge as e:
            if fixed or attempt == 2 or e.fits < 1:
                raise
            chunk_size = e.fits          # "auto": the estimate was short; size from the compiled program

    if writer:
        out.mkdir(parents=True, exist_ok=True)
        if not resume:
            _write_atomic(out / CONFIG_COPY, lambda t: t.write_text(cfg.text))
            _write_json(out / MANIFEST, {
                "format": FORMAT, "version": FORMAT_VERSION, "name": cfg.name, "digest": digest,
                "code": code_digest(), "inputs": inputs, "n_samples": n, "chunk_size": pl.chunk_size,
                "n_chunks": pl.n_chunks,
                "parameters": list(cfg.names), "experiments": list(cfg.labels), "config": cfg.source,
                "x64": cfg.run.x64, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "jax": jax.__version__,
                "devices": [str(d) for d in devices]})
        (out / PARTS).mkdir(exist_ok=True)
        for p in (out / PARTS).glob(".*.tmp"):      # a write interrupted by a kill
            p.unlink()
    done = np.array([writer and _part_ok(_part_path(out, k), pl.chunk_rows(k),
                                         values_all[pl.chunk_rows(k).start:pl.chunk_rows(k).stop], cfg, digest)
                     for k in range(pl.n_chunks)])
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        done = np.asarray(multihost_utils.broadcast_one_to_all(done))
    todo = [k for k in range(pl.n_chunks) if not done[k]]
    skipped = tuple(k for k in range(pl.n_chunks) if done[k])
    traj_store = (_open_trajectories(out, cfg, problem, pl, create=not resume)
                  if cfg.trajectories and writer else None)

    prog = Progress(n, sum(len(pl.chunk_rows(k)) for k in skipped), problem.steps_per_sample, pl.n_chunks,
                    stream=stream, bar=progress)

    def padded(k):
        rows = pl.chunk_rows(k)
        v = values_all[rows.start:rows.stop]
        return np.concatenate([v, np.repeat(v[-1:], pl.padded_chunk - len(v), axis=0)]), rows

    def finish(k, rows, result):
        host = _to_host(result)
        m = host[0][: len(rows)]
        if writer:
            if traj_store is not None:
                for name, arr in host[1].items():
                    traj_store[name][rows.start:rows.stop] = arr[: len(rows)]
            table = _chunk_table(cfg, rows, values_all[rows.start:rows.stop], m, digest)
            import pyarrow.parquet as pq
            _write_atomic(_part_path(out, k), lambda t: pq.write_table(table, t))
        prog.update(k, len(rows))
        if on_chunk is not None:
            on_chunk(k)

    t0 = time.perf_counter()
    pending = None
    try:
        for k in todo:
            v, rows = padded(k)
            result = ex.dispatch(v)                    # asynchronous: runs while the last chunk is written
            if pending is not None:
                finish(*pending)
            pending = (k, rows, result)
        if pending is not None:
            finish(*pending)
    finally:
        prog.close()
    seconds = time.perf_counter() - t0

    if writer:
        _consolidate(out, cfg, pl, digest)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("coexos-id sweep done")
    return SweepResult(out / RESULTS, tuple(todo), skipped, pl, seconds, ex.compiled_bytes)


def _consolidate(out: Path, cfg: SweepConfig, pl: Plan, digest: str) -> None:
    """Parts -> results.parquet (atomic), then remove the parts."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    tables = [pq.read_table(_part_path(out, k)) for k in range(pl.n_chunks)]
    table = pa.concat_tables(tables).replace_schema_metadata(None)
    if not np.array_equal(table.column(SAMPLE).to_numpy(), np.arange(pl.n_samples)):
        raise RuntimeError(f"{out}: the parts do not cover samples 0..{pl.n_samples - 1}")   # a bug, not a user error
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "name": cfg.name, "digest": digest,
            "parameters": list(cfg.names), "experiments": list(cfg.labels), "units": units_of(cfg),
            "design": cfg.design, "seed": cfg.seed, "chunk_size": pl.chunk_size, "x64": cfg.run.x64,
            "window_phases": list(cfg.window_phases)}
    table = table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    _write_atomic(out / RESULTS, lambda t: pq.write_table(table, t))
    shutil.rmtree(out / PARTS, ignore_errors=True)


def run_config(path: str | Path, out: str | Path, **kw) -> SweepResult:
    """Load a sweep file and run it (the JAX precision must be set before: ``jaxsetup.configure``)."""
    return run_sweep(load_config(path), out, **kw)
