"""The files of a sweep directory, and the digests that decide whether finished chunks can be kept.

**Files** (``DIR/``)::

    manifest.json         what the sweep is (config digest, chunk size, sample count); written first
    config.toml           the configuration as given
    parts/chunk-NNNNNN.parquet   one per finished chunk, written to a temporary name and renamed
    trajectories.zarr/    optional: d_m, angle_rad, torque_nm, tissue_force_n (sample, experiment, time, ...)
    results.parquet       the final table (atomic rename), after which ``parts/`` is removed

Every file goes through :func:`coexos_id.fileio.write_atomic` (fsynced), so a killed sweep leaves
only whole files.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from coexos_id import fileio
from coexos_id.sweep.config import SweepConfig, SweepConfigError
from coexos_id.sweep.plan import Plan, SweepInputs

FORMAT = "coexos-id/sweep"
FORMAT_VERSION = 1
META_KEY = b"coexos-id"
MANIFEST, RESULTS, PARTS, TRAJECTORIES, CONFIG_COPY = (
    "manifest.json", "results.parquet", "parts", "trajectories.zarr", "config.toml")
OUR_FILES = (MANIFEST, RESULTS, PARTS, TRAJECTORIES, CONFIG_COPY)
SAMPLE = "sample"


# What the numbers depend on besides the configuration: every module whose code computes them
# (the model, the physics -- MJX and the native engine: its C source, the flags it is built with and
# the code that loads and drives it --, the references, both chunk executors and their metrics, the
# design and the table's columns) and the library versions.  A resume refuses to mix results of
# different code.
_CODE_FILES = ("model/names.py", "model/params.py", "model/units.py", "model/anthropometry.py",
               "model/kinematics.py", "model/build.py", "physics/forcelaws.py", "physics/forces.py",
               "physics/sim.py", "physics/backend.py", "physics/native/coexos_plugin.c",
               "physics/native/build.py", "physics/native/library.py", "physics/native/engine.py",
               "experiments/protocol.py", "experiments/simulate.py", "sweep/design.py", "sweep/plan.py",
               "sweep/execute.py", "sweep/native.py", "sweep/metrics.py", "sweep/files.py")


def _code_text(path: Path) -> str:
    """A module's syntax tree without docstrings: edits of comments and documentation do not count.
    Other sources (the plugin's C) count byte for byte."""
    import ast
    if path.suffix != ".py":
        return path.read_text()
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, include_attributes=False)


def code_digest(pkg: Path | None = None) -> str:
    """Digest of the code and models that compute a sweep's numbers, and of the library versions.

    ``pkg``: the package directory (default: this one; tests pass an edited copy), with ``models/`` beside it.
    """
    import hashlib
    from importlib import metadata
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parents[1] if pkg is None else Path(pkg)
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


def write(path: Path, write_to: Callable[[Path], None]) -> None:
    """A sweep file, atomically and fsynced (``write_to(tmp)`` writes the temporary file)."""
    fileio.write_atomic(path, write_to, fsync=True)


def write_json(path: Path, doc: dict) -> None:
    """A sweep's JSON file, atomically and fsynced."""
    fileio.write_json_atomic(path, doc, fsync=True)


def columns_of(cfg: SweepConfig) -> list[str]:
    """The results table's columns: the sample index, the parameters, then ``label.metric``."""
    from coexos_id.sweep.metrics import metric_names
    return [SAMPLE, *cfg.names] + [f"{lab}.{m}" for lab in cfg.labels for m in metric_names(cfg.metrics)]


def units_of(cfg: SweepConfig) -> dict[str, str]:
    """Column -> unit (the suffix spelled out; '' for flags and the index)."""
    from coexos_id.model.units import unit_of
    suffix = {"_m_rad": "m*rad", "_nm": "N*m", "_n": "N", "_m": "m", "_rad": "rad", "_s": "s"}
    out = {}
    for c in columns_of(cfg):
        if c in cfg.names:
            out[c] = unit_of(c)
            continue
        out[c] = next((u for s, u in suffix.items() if c.endswith(s)), "")
    return out


def chunk_table(cfg: SweepConfig, rows: range, values: np.ndarray, metrics: np.ndarray, digest: str):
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
    return pa.table(cols, metadata={META_KEY: fileio.dumps_json(meta, "sweep chunk metadata").encode()})


def part_path(out: Path, k: int) -> Path:
    return out / PARTS / f"chunk-{k:06d}.parquet"


def part_ok(path: Path, rows: range, values: np.ndarray, cfg: SweepConfig, digest: str) -> bool:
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
        raise SweepConfigError(f"{path}: not a sweep results table ({' '.join(str(e).split())})") from None
    if meta.get("format") != FORMAT:
        raise SweepConfigError(f"{path}: not a sweep results table (format {meta.get('format')!r})")
    return t, meta


def open_trajectories(out: Path, cfg: SweepConfig, inputs: SweepInputs, pl: Plan, create: bool):
    """The zarr store of the trajectories: a new one (``create``) or the one a resumed sweep began."""
    import zarr

    from coexos_id.sweep.metrics import TRAJECTORY_FIELDS
    path = out / TRAJECTORIES
    n_exp, t_log = inputs.phase.shape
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
    time_s = np.arange(t_log)[::every] * inputs.sim.log_dt
    g.create_array("time_s", data=time_s, chunks=time_s.shape)
    g.create_array("phase", data=inputs.phase[:, ::every].astype(np.int32), chunks=(n_exp, t_out))
    g.create_array("valid", data=inputs.valid[:, ::every], chunks=(n_exp, t_out))
    g.attrs.update({"format": FORMAT + "/trajectories", "experiments": list(cfg.labels),
                    "parameters": list(cfg.names), "units": {"d_m": "m", "angle_rad": "rad", "torque_nm": "N*m",
                                                             "tissue_force_n": "N", "time_s": "s"},
                    "slider": ["P1", "P2", "P3", "P4"], "joint": ["R1", "R2", "R3", "R4", "R5"],
                    "cuff": ["upper_arm", "forearm"], "axis": ["x", "y", "z"],
                    "note": "sample k's parameters are row k of results.parquet; NaN where not yet written"})
    return g


def is_sweep(out: Path) -> bool:
    """Whether ``out`` holds a sweep: its ``manifest.json`` is a sweep's (format ``coexos-id/sweep``)."""
    try:
        doc = json.loads((Path(out) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == FORMAT


def foreign_contents(out: Path) -> list[str]:
    """The entries of ``out`` that keep it from being a sweep's folder ([] if it is a sweep, empty or missing).

    A folder that is not a sweep's (no sweep manifest) but holds anything besides the temporary
    files a killed sweep leaves is not the tool's to write into or clear."""
    out = Path(out)
    if not out.is_dir() or is_sweep(out):
        return []
    ours_tmp = tuple(f".{name}." for name in OUR_FILES)
    return sorted(p.name for p in out.iterdir() if not (p.name.startswith(ours_tmp) and p.name.endswith(".tmp")))


def clear(out: Path) -> None:
    """Remove this sweep's files from ``out`` (and temporary files a kill left); only a sweep's folder."""
    if foreign_contents(out):
        raise SweepConfigError(f"{out}: not a sweep's folder (no sweep manifest.json); nothing was removed")
    for name in OUR_FILES:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    for name in OUR_FILES:
        for p in out.glob(f".{name}.*.tmp"):
            p.unlink()


def consolidate(out: Path, cfg: SweepConfig, pl: Plan, digest: str, backend: str) -> None:
    """Parts -> results.parquet (atomic), then remove the parts; ``backend``: the engine that computed them."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    tables = [pq.read_table(part_path(out, k)) for k in range(pl.n_chunks)]
    table = pa.concat_tables(tables).replace_schema_metadata(None)
    if not np.array_equal(table.column(SAMPLE).to_numpy(), np.arange(pl.n_samples)):
        raise RuntimeError(f"{out}: the parts do not cover samples 0..{pl.n_samples - 1}")   # a bug, not a user error
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "name": cfg.name, "digest": digest,
            "parameters": list(cfg.names), "experiments": list(cfg.labels), "units": units_of(cfg),
            "design": cfg.design, "seed": cfg.seed, "chunk_size": pl.chunk_size, "x64": cfg.run.x64,
            "window_phases": list(cfg.window_phases), "backend": backend}
    table = table.replace_schema_metadata({META_KEY: fileio.dumps_json(meta, str(out / RESULTS)).encode()})
    write(out / RESULTS, lambda t: pq.write_table(table, t))
    shutil.rmtree(out / PARTS, ignore_errors=True)
