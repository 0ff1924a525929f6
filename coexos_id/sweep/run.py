"""Parameter sweeps: many trials at once, vectorised, sharded over every device, resumable.

Layers (one module each)::

    config, schema, design  (TOML -> checked SweepConfig; the sample points)   pure Python, no JAX
    plan      (SweepInputs: simulator, base parameters, padded references; bytes per sample
               -> chunk size, refusing what cannot fit)                         before any compile
    execute   (run.backend = "mjx": jit(shard_map(vmap_samples(vmap_experiments(rollout -> metrics)))))
    native    (run.backend = "native": samples x experiments as lanes of mujoco.rollout -> metrics)
    files     (the sweep directory: manifest, parts, results table, trajectories; digests)
    run       (run_sweep: chunks -> Parquet parts -> one table; resume)

**Backends.**  ``run.backend`` picks the engine: ``"native"`` (the C plugin under C MuJoCo, all
cores, nothing to compile), ``"mjx"`` (the compiled JAX program, sharded over the devices) or
``"auto"`` (native when JAX computes on the CPU).  Both write the same files; their numbers agree
to rounding (``tests/test_sweep.py``), so a sweep resumes only on the backend it started with.

**Pipelining.**  The next chunk is dispatched before the previous one's results are written, so
the host's I/O overlaps the device's work (``execute`` has how a chunk runs on the devices, ``native``
on the host's threads).

**Resume.**  A killed sweep leaves only whole part files (a rename is atomic), so
``--resume`` recomputes exactly the chunks without one; the chunk size comes
from the manifest, so chunk contents and hence the results are identical.
Trajectories of a chunk are written before its part file, so a part's
existence implies its trajectories are complete (``files`` has the directory's layout).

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
import json
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from coexos_id.sweep import files
from coexos_id.sweep.config import SweepConfig, SweepConfigError, load_config
from coexos_id.sweep.design import design
from coexos_id.sweep.execute import Executor, ProgramTooLarge, make_executor
from coexos_id.sweep.files import CONFIG_COPY, MANIFEST, PARTS, RESULTS
from coexos_id.sweep.native import NativeExecutor, make_native_executor
from coexos_id.sweep.plan import (
    Plan,
    SweepInputs,
    build_inputs,
    inputs_digest,
    plan_chunks,
)

MODES = ("new", "overwrite", "resume")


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


# ---------------------------------------------------------------------------
# The driver, stage by stage

def run_sweep(cfg: SweepConfig, out: str | Path, *, mode: str = "new", devices=None,
              chunk_size: int | None = None, progress: bool | None = None,
              on_chunk: Callable[[int], None] | None = None, stream=None) -> SweepResult:
    """Run (or resume) a sweep into ``out``.

    ``mode``: ``"new"`` refuses a directory holding a sweep, ``"overwrite"`` deletes
    that sweep's files first, ``"resume"`` continues it (or starts one if there is
    none).  ``devices``: the devices to shard over (default ``jax.devices()``; the
    ``mjx`` backend only: the native one runs on the host's threads).
    ``chunk_size`` overrides ``run.chunk_size`` for a new sweep.  ``progress``:
    force the bar on/off (default: on a terminal).  ``on_chunk(k)`` is called
    after chunk ``k``'s files are in place.
    """
    import jax
    out = _check_request(cfg, out, mode)
    writer = jax.process_index() == 0
    devices = list(jax.devices() if devices is None else devices)
    digest = cfg.digest()
    if mode == "overwrite" and writer:
        files.clear(out)
    manifest = _resumed_manifest(cfg, out, digest) if mode == "resume" and (out / MANIFEST).exists() else None
    if manifest is not None:
        if (finished := _finished(out, manifest, len(devices), writer)) is not None:
            return finished
        chunk_size = int(manifest["chunk_size"])
    values = design(cfg)
    inputs = build_inputs(cfg)
    inputs_d = inputs_digest(inputs)
    if manifest is not None:
        _check_resumed_inputs(cfg, out, manifest, inputs, inputs_d)
    key = ("chunk size (from the manifest)" if manifest is not None else
           "--chunk-size" if chunk_size is not None else "run.chunk_size")
    pl, ex = _compile(inputs, len(values), devices, chunk_size, key)
    if writer:
        _prepare(out, cfg, pl, ex, digest, inputs_d, new=manifest is None)
    todo, skipped = _todo(out, cfg, pl, values, digest, writer)
    traj = (files.open_trajectories(out, cfg, inputs, pl, create=manifest is None)
            if cfg.trajectories and writer else None)
    prog = Progress(len(values), sum(len(pl.chunk_rows(k)) for k in skipped), inputs.steps_per_sample,
                    pl.n_chunks, stream=stream, bar=progress)
    finish = _Finisher(out, cfg, values, digest, writer, traj, prog, on_chunk, ex.fetch)
    seconds = _run_chunks(ex, pl, todo, values, finish, prog)
    if writer:
        files.consolidate(out, cfg, pl, digest, inputs.backend)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices("coexos-id sweep done")
    return SweepResult(out / RESULTS, tuple(todo), skipped, pl, seconds, ex.compiled_bytes)


def _check_request(cfg: SweepConfig, out: str | Path, mode: str) -> Path:
    """Refuse a bad mode, a file as ``out``, a precision JAX does not run in, or a sweep to keep (``new``)."""
    import jax
    if mode not in MODES:
        raise ValueError(f"mode must be new, overwrite or resume, got {mode!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepConfigError(f"{out}: exists and is not a directory")
    if bool(jax.config.jax_enable_x64) != cfg.run.x64:
        raise SweepConfigError(
            f"{cfg.source}: run.x64 = {str(cfg.run.x64).lower()} but JAX runs in "
            f"{'float64' if jax.config.jax_enable_x64 else 'float32'}; call "
            f"coexos_id.jaxsetup.configure(x64={cfg.run.x64}) before JAX is used (the CLI does)")
    if foreign := files.foreign_contents(out):
        shown = ", ".join(foreign[:5]) + (f" (+{len(foreign) - 5} more)" if len(foreign) > 5 else "")
        raise SweepConfigError(
            f"{out}: not a sweep's folder (it holds {shown} and no sweep manifest.json); nothing there is "
            f"changed -- give --out a new or empty folder")
    if mode == "new" and ((out / MANIFEST).exists() or (out / RESULTS).exists()):
        raise FileExistsError(f"{out} holds a sweep; pass --resume to continue it or --overwrite to start again")
    return out


def _resumed_manifest(cfg: SweepConfig, out: Path, digest: str) -> dict:
    """The manifest of the sweep to resume, checked against this configuration and this code."""
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SweepConfigError(f"{out / MANIFEST}: unreadable ({e}); start again with --overwrite") from None
    if manifest.get("format") != files.FORMAT or manifest.get("digest") != digest:
        raise SweepConfigError(
            f"{out}: --resume: {cfg.source} is not the configuration this sweep was started with "
            f"(parameters, design, experiments, metrics or precision differ); resume with the original "
            f"({out / CONFIG_COPY}) or start again with --overwrite")
    if manifest.get("code") != files.code_digest():
        raise SweepConfigError(
            f"{out}: --resume: the model, physics or library versions changed since this sweep started, "
            f"so finished and new chunks would not agree; start again with --overwrite")
    return manifest


def _check_resumed_inputs(cfg: SweepConfig, out: Path, manifest: dict, inputs: SweepInputs, inputs_d: str) -> None:
    """A resumed sweep must keep its numeric inputs and its engine (their numbers agree only to rounding)."""
    if manifest.get("inputs") != inputs_d:
        raise SweepConfigError(
            f"{out}: --resume: the base parameters ({cfg.base_params or 'defaults'}) or the simulation inputs "
            f"changed since this sweep started; restore them or start again with --overwrite")
    started = manifest.get("backend", "mjx")
    if started != inputs.backend:
        raise SweepConfigError(
            f"{cfg.source}: [run] backend: this sweep ({out}) was started on the {started} backend and "
            f"{cfg.run.backend!r} gives {inputs.backend} here; set backend = \"{started}\" to resume it "
            f"or start again with --overwrite")


def _finished(out: Path, manifest: dict, n_devices: int, writer: bool) -> SweepResult | None:
    """The result of a resumed sweep whose table is already complete (its parts removed), else None."""
    if not (out / RESULTS).exists():
        return None
    try:
        t, _ = files.read_results(out)
    except SweepConfigError:
        return None
    if t.num_rows != manifest["n_samples"]:
        return None
    if writer and (out / PARTS).exists():
        shutil.rmtree(out / PARTS)
    pl = Plan(t.num_rows, int(manifest["chunk_size"]), n_devices, 0, 0, "")
    return SweepResult(out / RESULTS, (), tuple(range(pl.n_chunks)), pl, 0.0, None)


def _compile(inputs: SweepInputs, n: int, devices, chunk_size: int | None,
             key: str) -> tuple[Plan, Executor | NativeExecutor]:
    """Plan the chunks and compile their program; an "auto" chunk the compiled program finds too large
    is sized again from the program's own memory figure (up to three tries).  The native backend
    compiles nothing."""
    if inputs.backend == "native":
        import jax
        if jax.process_count() > 1:
            raise SweepConfigError(f'{inputs.cfg.source}: [run] backend: the native engine runs on one host; '
                                   f'use backend = "mjx" for a sweep over several processes')
        pl = plan_chunks(inputs, n, devices, chunk_size, key=key)
        return pl, make_native_executor(inputs, pl)
    fixed = chunk_size is not None or inputs.cfg.run.chunk_size is not None
    for attempt in range(3):
        pl = plan_chunks(inputs, n, devices, chunk_size, key=key)
        try:
            return pl, make_executor(inputs, pl, devices, key)
        except ProgramTooLarge as e:
            if fixed or attempt == 2 or e.fits < 1:
                raise
            chunk_size = e.fits
    raise AssertionError("unreachable")


def _prepare(out: Path, cfg: SweepConfig, pl: Plan, ex, digest: str, inputs_d: str, new: bool) -> None:
    """The directory of the sweep: its config copy and manifest (a new sweep), ``parts/`` clean of temporaries."""
    import jax
    out.mkdir(parents=True, exist_ok=True)
    if new:
        files.write_json(out / MANIFEST, {
            "format": files.FORMAT, "version": files.FORMAT_VERSION, "name": cfg.name, "digest": digest,
            "code": files.code_digest(), "inputs": inputs_d, "n_samples": pl.n_samples,
            "chunk_size": pl.chunk_size, "n_chunks": pl.n_chunks,
            "parameters": list(cfg.names), "experiments": list(cfg.labels), "config": cfg.source,
            "x64": cfg.run.x64, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "jax": jax.__version__,
            "backend": ex.inputs.backend, "devices": ex.devices_text()})
        files.write(out / CONFIG_COPY, lambda t: t.write_text(cfg.text))     # after the manifest: it marks ours
    (out / PARTS).mkdir(exist_ok=True)
    for p in (out / PARTS).glob(".*.tmp"):      # a write interrupted by a kill
        p.unlink()


def _todo(out: Path, cfg: SweepConfig, pl: Plan, values: np.ndarray, digest: str,
          writer: bool) -> tuple[list[int], tuple[int, ...]]:
    """Chunks still to compute and chunks whose part files are finished and match (the writer decides)."""
    import jax
    done = np.array([writer and files.part_ok(files.part_path(out, k), rows, values[rows.start:rows.stop], cfg,
                                              digest)
                     for k, rows in ((k, pl.chunk_rows(k)) for k in range(pl.n_chunks))])
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        done = np.asarray(multihost_utils.broadcast_one_to_all(done))
    return ([k for k in range(pl.n_chunks) if not done[k]], tuple(k for k in range(pl.n_chunks) if done[k]))


@dataclasses.dataclass
class _Finisher:
    """What happens when a chunk's results arrive: trajectories, then the part file, then progress."""
    out: Path
    cfg: SweepConfig
    values: np.ndarray
    digest: str
    writer: bool
    traj: object                 # zarr group or None
    prog: Progress
    on_chunk: Callable[[int], None] | None
    fetch: Callable                # the executor's: its results -> NumPy on the host

    def __call__(self, k: int, rows: range, result) -> None:
        host = self.fetch(result)
        m = host[0][: len(rows)]
        if self.writer:
            if self.traj is not None:
                for name, arr in host[1].items():
                    self.traj[name][rows.start:rows.stop] = arr[: len(rows)]
            table = files.chunk_table(self.cfg, rows, self.values[rows.start:rows.stop], m, self.digest)
            import pyarrow.parquet as pq
            files.write(files.part_path(self.out, k), lambda t: pq.write_table(table, t))
        self.prog.update(k, len(rows))
        if self.on_chunk is not None:
            self.on_chunk(k)


def _run_chunks(ex: Executor | NativeExecutor, pl: Plan, todo: list[int], values: np.ndarray, finish: _Finisher,
                prog: Progress) -> float:
    """Dispatch each chunk before the last one's results are written -> seconds taken."""
    t0 = time.perf_counter()
    pending = None
    try:
        for k in todo:
            rows = pl.chunk_rows(k)
            v = values[rows.start:rows.stop]
            if ex.pads:                                # one compiled shape for every chunk
                v = np.concatenate([v, np.repeat(v[-1:], pl.padded_chunk - len(v), axis=0)])
            result = ex.dispatch(v)                    # asynchronous: runs while the last chunk is written
            if pending is not None:
                finish(*pending)
            pending = (k, rows, result)
        if pending is not None:
            finish(*pending)
    finally:
        prog.close()
    return time.perf_counter() - t0


def run_config(path: str | Path, out: str | Path, **kw) -> SweepResult:
    """Load a sweep file and run it (the JAX precision must be set before: ``jaxsetup.configure``)."""
    return run_sweep(load_config(path), out, **kw)
