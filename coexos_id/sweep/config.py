"""Sweep configuration: a TOML file -> a frozen, checked :class:`SweepConfig`.

Everything a user can get wrong is checked here, before JAX is touched, and
reported as one :class:`SweepConfigError` naming the file and the key
(``[parameters."sliders.P3.stiffness_n_per_m"] range``) and what to do.

Format (``fit/sweeps/*.toml`` are worked examples)::

    [sweep]
    name = "p3-spring"            # free text
    design = "sobol"              # "grid" | "lhs" | "sobol"
    n_samples = 1024              # lhs / sobol (sobol: a power of two); grid: from `steps`
    seed = 7                      # lhs / sobol scrambling
    base_params = "p.json"        # optional parameter file (relative to this file); default: defaults
    side = "right"                # "right" | "left"
    sex = "male"                  # "male" | "female"
    substeps = 10                 # simulation steps (1 ms) per logged sample

    [parameters]                  # flat names of `coexos-id params --list`; SI units, stated
    "sliders.P3.stiffness_n_per_m" = { range = [50.0, 600.0], unit = "N/m" }   # grid: add steps = 5
    "tissue.upper_arm.elastic_n_per_m" = { range = [100.0, 2000.0], unit = "N/m", scale = "log" }
    "sliders.P3.preload_n" = { values = [0.0, 3.0, 6.0], unit = "N" }

    [[experiments]]               # protocol.experiment(name, ...) options; one or more
    name = "I"
    label = "I"                   # column prefix; default: the name
    speed_deg_s = 15.0            # any TrialSpec field: plane_deg, elbow_deg, released, hold_s, ...
    seconds = 20.0                # optional: cut the trial's horizon

    [metrics]
    include = ["d_max", "loop_area", "torque", "cuff_force", "range"]   # default: all
    window_phases = [3, 4, 5]     # protocol phases the metrics cover (default: the 45-120-45 cycle)

    [output]
    trajectories = false          # also store trajectories (zarr)
    trajectory_every = 1          # keep every k-th logged sample

    [run]                         # execution only: changes the results at most by rounding
    backend = "auto"              # "native" | "mjx" | "auto" (native when JAX computes on the CPU)
    x64 = false                   # MJX's precision (the native engine computes in float64 always)
    chunk_size = "auto"           # or an integer (samples per call, all devices / threads together)
    max_chunk_size = 16384        # default: 4096 per accelerator, 64 per CPU device, 16 per native thread
    memory_fraction = 0.6         # of the free device (native: host) memory a chunk may use
    # memory_limit_gb = 8.0       # memory per device, instead of asking the device

``run.backend``: ``"native"`` runs every (sample, experiment) as a lane of ``mujoco.rollout`` on
all cores with the C plugin's physics (:mod:`coexos_id.sweep.native`: nothing compiles, and on a
CPU it is at least as fast as the batched MJX program, ``benchmarks/sweep_throughput``); ``"mjx"`` compiles one
JAX program and shards the samples over the devices (:mod:`coexos_id.sweep.execute`; the choice
for GPUs).  The two agree to rounding (float64: within
1e-9 of each value, ``tests/test_sweep.py``) and write the same files; a sweep resumes only
on the backend it was started with.  ``x64 = false`` with the native backend stores float32
trajectories of float64 results.

The file is parsed by :func:`coexos_id.fileio.parse_toml`; each table is checked by
:func:`coexos_id.fileio.check_table` against its dataclass below (``SweepTable``, ``RunSettings``,
``MetricsTable``, ``OutputTable``; per entry ``AxisEntry`` and ``ExperimentTable``), every key and
type problem of those at once; what depends on several keys or on the parameters' bounds is
checked after.  Every message reads ``FILE: [table] key: what is wrong``.  The sampling design
(grid, Latin hypercube, Sobol) is :mod:`coexos_id.sweep.design`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from pathlib import Path
from typing import Any

from coexos_id import fileio
from coexos_id.sweep.schema import (
    METRIC_GROUPS,
    AxisEntry,
    ExperimentTable,
    MetricsTable,
    OutputTable,
    RunSettings,
    SweepConfigError,
    SweepTable,
)

TABLES = ("sweep", "parameters", "experiments", "metrics", "output", "run")
_LABEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
MAX_SAMPLES = 50_000_000


# ---------------------------------------------------------------------------
# The checked configuration

@dataclasses.dataclass(frozen=True)
class ParamAxis:
    """One swept parameter: a range ``[lo, hi]`` (``values`` empty) or a list of values."""
    name: str
    unit: str
    lo: float = math.nan
    hi: float = math.nan
    values: tuple[float, ...] = ()
    steps: int = 0                 # grid designs only
    log: bool = False

    @property
    def is_list(self) -> bool:
        return bool(self.values)


@dataclasses.dataclass(frozen=True)
class ExperimentEntry:
    label: str
    name: str
    options: tuple[tuple[str, Any], ...]   # keyword arguments of protocol.experiment, sorted
    seconds: float | None

    def spec(self):
        from coexos_id.experiments import protocol
        return protocol.experiment(self.name, **dict(self.options))


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    source: str
    name: str
    design: str
    n_samples: int                           # lhs / sobol points (before crossing with lists); grid: 0
    seed: int
    base_params: str | None                  # resolved path
    side: str
    sex: str
    substeps: int
    parameters: tuple[ParamAxis, ...]
    experiments: tuple[ExperimentEntry, ...]
    metrics: tuple[str, ...]
    window_phases: tuple[int, ...]
    trajectories: bool
    trajectory_every: int
    run: RunSettings
    text: str                                # the file as given

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.parameters)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(e.label for e in self.experiments)

    def results_key(self) -> dict:
        """Everything that determines the results (not ``run``): hashed into the manifest."""
        d = dataclasses.asdict(self)
        for k in ("source", "text", "run", "name"):
            d.pop(k)
        d["x64"] = self.run.x64             # precision changes the numbers
        return d

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.results_key(), sort_keys=True, default=str).encode()).hexdigest()


# ---------------------------------------------------------------------------
# Parsing

def _err(source: str, where: str, msg: str) -> SweepConfigError:
    """``FILE: [where] msg`` (``where`` names the table, and the key after it where there is one)."""
    return SweepConfigError(f"{source}: [{where}] {msg}")


def load_config(path: str | Path) -> SweepConfig:
    """Read and check a sweep file (no JAX computation; parameters checked against ``params``)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SweepConfigError(f"{path}: no such sweep file") from None
    except UnicodeDecodeError as e:
        raise SweepConfigError(f"{path}: not a text file ({e})") from None
    return parse_config(text, str(path), base_dir=path.parent)


def parse_config(text: str, source: str = "<sweep>", base_dir: Path | None = None) -> SweepConfig:
    """Parse and check a sweep file's text; ``base_dir`` resolves a relative ``sweep.base_params``."""
    doc = fileio.parse_toml(text, source, SweepConfigError)
    tables = _check_tables(doc, source)
    sw, run, met, out = (tables[k] for k in ("sweep", "run", "metrics", "output"))
    base = sw.get("base_params")
    if base is not None and not Path(base).is_absolute() and base_dir is not None:
        base = str(base_dir / base)
    design = sw.get("design", "lhs")
    if design == "grid" and "n_samples" in sw:
        raise _err(source, "sweep", "n_samples: a grid's size is the product of its `steps` and `values`; "
                   "remove n_samples")
    axes = _parse_parameters(doc.get("parameters", {}), design, source, base)
    n_samples = _check_size(sw, design, axes, source)
    exps = _parse_experiments(doc.get("experiments"), source)
    cfg = SweepConfig(source=source, name=sw.get("name", Path(source).stem), design=design,
                      n_samples=n_samples, seed=sw.get("seed", 0), base_params=base, side=sw.get("side", "right"),
                      sex=sw.get("sex", "male"), substeps=sw.get("substeps", 10), parameters=axes, experiments=exps,
                      metrics=met.get("include", METRIC_GROUPS), window_phases=met.get("window_phases", (3, 4, 5)),
                      trajectories=out.get("trajectories", False), trajectory_every=out.get("trajectory_every", 1),
                      run=RunSettings(**run), text=text)
    check_windows(cfg)
    return cfg


def _check_tables(doc: dict, source: str) -> dict[str, dict]:
    """The key and type checks of ``[sweep]``, ``[run]``, ``[metrics]``, ``[output]``, all reported at once."""
    problems = []
    if unknown := sorted(set(doc) - set(TABLES)):
        problems.append(f"unknown key(s) {unknown} at the top level; known: {list(TABLES)}")
    if "parameters" in doc and not isinstance(doc["parameters"], dict):
        problems.append("[parameters] must be a table")
    out = {}
    for key, schema in (("sweep", SweepTable), ("run", RunSettings), ("metrics", MetricsTable),
                        ("output", OutputTable)):
        out[key], probs = fileio.check_table(doc.get(key, {}), schema, key)
        problems += probs
    if problems:
        raise SweepConfigError(f"{source}: " + "; ".join(problems))
    return out


def _check_size(sw: dict, design: str, axes: tuple[ParamAxis, ...], source: str) -> int:
    """``sweep.n_samples`` against the design -> the design's point count (0 for a grid)."""
    n_lists = math.prod(len(a.values) for a in axes if a.is_list)
    if design == "grid":
        n_samples, total = 0, n_lists * math.prod(a.steps for a in axes if not a.is_list)
    else:
        if "n_samples" not in sw:
            raise _err(source, "sweep", f"n_samples: a {design} design needs n_samples (the number of points)")
        n_samples = sw["n_samples"]
        if not any(not a.is_list for a in axes):
            raise _err(source, "parameters", f"a {design} design needs at least one parameter with a range; "
                       "with lists only use design = \"grid\"")
        if design == "sobol" and n_samples & (n_samples - 1):
            lo = 1 << (n_samples.bit_length() - 1)
            raise _err(source, "sweep", f"n_samples: {n_samples}: a Sobol design keeps its balance only at a "
                       f"power of two; use {lo} or {2 * lo}")
        total = n_samples * n_lists
    if total > MAX_SAMPLES:
        raise _err(source, "sweep", f"{total} samples requested (more than {MAX_SAMPLES}); split the sweep")
    return n_samples


def _parse_parameters(table: dict, design: str, source: str, base_path: str | None) -> tuple[ParamAxis, ...]:
    from coexos_id.model import paramfile, params, units
    if not table:
        raise _err(source, "parameters", 'no parameters to sweep; add e.g. '
                   '"sliders.P3.stiffness_n_per_m" = { range = [50.0, 600.0], unit = "N/m" }')
    try:
        base = paramfile.load(base_path) if base_path else params.default_params()
    except params.ParameterError as e:
        raise _err(source, "sweep", f"base_params: {e}") from None
    known = params.flat_names(base)
    specs = params.spec_table(base)
    axes = []
    for name, entry in table.items():
        where = f'parameters."{name}"'
        if name not in known:
            close = [n for n in known if name.split(".")[-1] == n.split(".")[-1]][:4]
            hint = f" (did you mean {close}?)" if close else ""
            raise _err(source, where, f"unknown parameter{hint}; `coexos-id params --list` lists every name")
        if not isinstance(entry, dict):
            raise _err(source, where, f'expected {{ range = [lo, hi], unit = "{units.unit_of(name)}" }} '
                       f'or {{ values = [...], unit = "..." }}')
        kw, problems = fileio.check_table(entry, AxisEntry, where)
        if problems:
            raise SweepConfigError(f"{source}: " + "; ".join(problems))
        axis, checks = _axis(name, kw, design, source, where)
        spec = specs[name]
        for key, v in checks:
            if not spec.lo <= v <= spec.hi:
                raise _err(source, where, f"{key}: {v:g} {axis.unit} is outside the physical range "
                           f"[{spec.lo:g}, {spec.hi:g}] {axis.unit}; keep the sweep inside it")
        axes.append(axis)
    return tuple(axes)


def _axis(name: str, kw: dict, design: str, source: str, where: str) -> tuple[ParamAxis, list[tuple[str, float]]]:
    """One checked ``[parameters]`` entry -> its axis and the (key, value) pairs to hold to the bounds."""
    from coexos_id.model.units import unit_fix, unit_of
    want, unit = unit_of(name), kw.get("unit")
    if unit is None:
        raise _err(source, where, f'unit: missing; this parameter is in {want!r} (write unit = "{want}")')
    if unit != want:
        hint = unit_fix(unit)
        raise _err(source, where, f"unit: {unit!r} given, the parameter is in {want!r}"
                   + (f": {hint}" if hint else "; convert the numbers to SI"))
    if ("range" in kw) == ("values" in kw):
        raise _err(source, where, "give exactly one of `range = [lo, hi]` and `values = [...]`")
    if "values" in kw:
        vals = kw["values"]
        if not vals:
            raise _err(source, where, "values: empty list; give at least one value")
        if len(set(vals)) != len(vals):
            raise _err(source, where, "values: repeated values")
        for opt in ("steps", "scale"):
            if opt in kw:
                raise _err(source, where, f"{opt}: applies to ranges only")
        return ParamAxis(name, unit, values=vals), [(f"values[{i}]", v) for i, v in enumerate(vals)]
    rng, log = kw["range"], kw.get("scale") == "log"
    if len(rng) != 2:
        raise _err(source, where, f"range: {list(rng)!r}: expected [lo, hi]")
    lo, hi = rng
    if lo > hi:
        raise _err(source, where, f"range: lo = {lo:g} > hi = {hi:g}; write [lo, hi] in increasing order")
    if lo == hi:
        raise _err(source, where, f"range: empty range [{lo:g}, {hi:g}]; to fix a value use "
                   f"values = [{lo:g}] (or set it in the base parameter file)")
    if log and lo <= 0:
        raise _err(source, where, f"scale: a log scale needs lo > 0 (lo = {lo:g})")
    if design == "grid" and "steps" not in kw:
        raise _err(source, where, "steps: a grid design needs the number of points of each range")
    if design != "grid" and "steps" in kw:
        raise _err(source, where, f"steps: applies to grid designs only (this is a {design} design)")
    axis = ParamAxis(name, unit, lo=lo, hi=hi, steps=kw.get("steps") or 0, log=log)
    return axis, [("range[0]", lo), ("range[1]", hi)]


def _parse_experiments(entries, source: str) -> tuple[ExperimentEntry, ...]:
    from coexos_id.experiments import protocol
    if entries is None:
        raise _err(source, "experiments", 'no experiment; add [[experiments]] with name = "I" (I-IV)')
    if not isinstance(entries, list) or not entries:
        raise _err(source, "experiments", "expected one or more [[experiments]] tables")
    out, labels = [], set()
    for k, e in enumerate(entries):
        where = f"experiments[{k}]"
        kw, problems = fileio.check_table(e, ExperimentTable, where)
        if problems:
            raise SweepConfigError(f"{source}: " + "; ".join(problems))
        name = kw.get("name")
        if name not in protocol.EXPERIMENTS:
            raise _err(source, where, f"name: {name!r}: unknown experiment; choose one of {list(protocol.EXPERIMENTS)}")
        label = kw.get("label", name)
        if not _LABEL_RE.match(label):
            raise _err(source, where, f"label: {label!r}: use letters, digits, '_' and '-'")
        if label in labels:
            raise _err(source, where, f"label: {label!r} is used twice; give each experiment its own label")
        labels.add(label)
        opts = {f: v for f, v in kw.items() if f not in ("name", "label", "seconds")}
        entry = ExperimentEntry(label, name, tuple(sorted(opts.items())), kw.get("seconds"))
        try:
            entry.spec()
        except (ValueError, TypeError) as err:
            raise _err(source, where, f"{err}") from None
        out.append(entry)
    return tuple(out)


def check_windows(cfg: SweepConfig, dt: float = 1e-3) -> None:
    """Every experiment must have logged samples inside the metric window within its horizon."""
    import numpy as np

    from coexos_id.experiments import protocol
    for k, e in enumerate(cfg.experiments):
        _, _, phase = protocol.reference(e.spec(), dt)
        n = len(phase) if e.seconds is None else min(len(phase), int(round(e.seconds / dt)))
        n_log = n // cfg.substeps
        if n_log < 2:
            raise _err(cfg.source, f"experiments[{k}]",
                       f"seconds: the trial has {n_log} logged sample(s); lengthen it or lower sweep.substeps")
        logged = phase[: n_log * cfg.substeps: cfg.substeps]
        if not np.isin(logged, cfg.window_phases).any():
            raise _err(cfg.source, f"experiments[{k}]", f"no logged sample of the metric window (phases "
                       f"{list(cfg.window_phases)}) within the horizon ({n * dt:g} s); lengthen `seconds` or "
                       f"set metrics.window_phases")
