"""Sweep configuration: a TOML file -> a frozen, checked :class:`SweepConfig`, and its sampling design.

Everything a user can get wrong is checked here, before JAX is touched, and
reported as one :class:`SweepConfigError` naming the file and the key
(``parameters."sliders.P3.stiffness_n_per_m".range``) and what to do.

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

    [run]                         # execution only: never changes the results
    x64 = false
    chunk_size = "auto"           # or an integer (samples per compiled call, all devices together)
    max_chunk_size = 16384        # default: 4096 per accelerator, 64 per CPU device
    memory_fraction = 0.6         # of the free device memory a chunk may use
    # memory_limit_gb = 8.0       # memory per device, instead of asking the device

Designs: ``grid`` is the full factorial of every parameter's points (a range
needs ``steps``); ``lhs`` and ``sobol`` draw ``n_samples`` points of the range
parameters with :mod:`scipy.stats.qmc`, and every listed parameter's values are
crossed with that set (each listed value gets the whole design), so the table
has ``n_samples * prod(len(values))`` rows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from coexos_id.model import names

DESIGNS = ("grid", "lhs", "sobol")
METRIC_GROUPS = ("d_max", "loop_area", "torque", "cuff_force", "range")
SIDES, SEXES = names.SIDES, names.SEXES
_LABEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
MAX_SAMPLES = 50_000_000


class SweepConfigError(ValueError):
    """A sweep configuration that cannot be run; the message names the file and key."""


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
class RunSettings:
    x64: bool = False
    chunk_size: int | None = None           # None = auto
    max_chunk_size: int | None = None       # None: 4096 per accelerator, 64 per CPU device
    memory_fraction: float = 0.6
    memory_limit_bytes: int | None = None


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

def _err(source: str, key: str, msg: str) -> SweepConfigError:
    return SweepConfigError(f"{source}: {key}: {msg}")


def _table(doc: dict, key: str, source: str) -> dict:
    v = doc.get(key, {})
    if not isinstance(v, dict):
        raise _err(source, key, "expected a table ([" + key + "])")
    return v


def _no_unknown(table: dict, allowed, source: str, where: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise _err(source, f"{where}.{unknown[0]}" if where else unknown[0],
                   f"unknown key; allowed keys are {sorted(allowed)}")


def _number(v, source, key) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(source, key, f"{v!r} is not a finite number")
    return float(v)


def _int(v, source, key, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise _err(source, key, f"{v!r}: expected an integer >= {lo}")
    return v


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
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SweepConfigError(f"{source}: not valid TOML ({e})") from None
    _no_unknown(doc, ("sweep", "parameters", "experiments", "metrics", "output", "run"), source, "")

    sw = _table(doc, "sweep", source)
    _no_unknown(sw, ("name", "design", "n_samples", "seed", "base_params", "side", "sex", "substeps"),
                source, "sweep")
    design = sw.get("design", "lhs")
    if design not in DESIGNS:
        raise _err(source, "sweep.design", f"{design!r}: choose one of {list(DESIGNS)}")
    seed = _int(sw.get("seed", 0), source, "sweep.seed", lo=0)
    side = sw.get("side", "right")
    if side not in SIDES:
        raise _err(source, "sweep.side", f"{side!r}: choose one of {list(SIDES)}")
    sex = sw.get("sex", "male")
    if sex not in SEXES:
        raise _err(source, "sweep.sex", f"{sex!r}: choose one of {list(SEXES)}")
    substeps = _int(sw.get("substeps", 10), source, "sweep.substeps")
    base = sw.get("base_params")
    if base is not None:
        if not isinstance(base, str):
            raise _err(source, "sweep.base_params", "expected a path to a parameter file")
        bp = Path(base)
        if not bp.is_absolute() and base_dir is not None:
            bp = base_dir / bp
        base = str(bp)

    run = _parse_run(_table(doc, "run", source), source)
    if design == "grid" and "n_samples" in sw:
        raise _err(source, "sweep.n_samples", "a grid's size is the product of its `steps` and "
                   "`values`; remove n_samples")
    axes = _parse_parameters(_table(doc, "parameters", source), design, source, base)
    n_lists = math.prod(len(a.values) for a in axes if a.is_list)
    n_range = sum(not a.is_list for a in axes)
    if design == "grid":
        n_samples = 0
        total = n_lists * math.prod(a.steps for a in axes if not a.is_list)
    else:
        if "n_samples" not in sw:
            raise _err(source, "sweep.n_samples", f"a {design} design needs n_samples (the number of points)")
        n_samples = _int(sw["n_samples"], source, "sweep.n_samples")
        if n_range == 0:
            raise _err(source, "parameters", f"a {design} design needs at least one parameter with a range; "
                       "with lists only use design = \"grid\"")
        if design == "sobol" and n_samples & (n_samples - 1):
            lo = 1 << (n_samples.bit_length() - 1)
            raise _err(source, "sweep.n_samples", f"{n_samples}: a Sobol design keeps its balance only at a "
                       f"power of two; use {lo} or {2 * lo}")
        total = n_samples * n_lists
    if total > MAX_SAMPLES:
        raise _err(source, "sweep", f"{total} samples requested (more than {MAX_SAMPLES}); split the sweep")

    exps = _parse_experiments(doc.get("experiments"), source)
    met = _table(doc, "metrics", source)
    _no_unknown(met, ("include", "window_phases"), source, "metrics")
    include = met.get("include", list(METRIC_GROUPS))
    if not isinstance(include, list) or not include:
        raise _err(source, "metrics.include", f"expected a non-empty list of {list(METRIC_GROUPS)}")
    bad = [m for m in include if m not in METRIC_GROUPS]
    if bad:
        raise _err(source, "metrics.include", f"unknown metric group(s) {bad}; choose from {list(METRIC_GROUPS)}")
    window = met.get("window_phases", [3, 4, 5])
    if window == "all":
        window = list(range(7))
    if (not isinstance(window, list) or not window
            or not all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= 6 for k in window)):
        raise _err(source, "metrics.window_phases", f"{window!r}: expected \"all\" or a list of protocol "
                   "phases 0-6 (0 settle, 1 ramp, 2 hold, 3 elevation, 4 hold, 5 descent, 6 hold)")
    out = _table(doc, "output", source)
    _no_unknown(out, ("trajectories", "trajectory_every"), source, "output")
    traj = out.get("trajectories", False)
    if not isinstance(traj, bool):
        raise _err(source, "output.trajectories", "expected true or false")
    every = _int(out.get("trajectory_every", 1), source, "output.trajectory_every")

    cfg = SweepConfig(source=source, name=str(sw.get("name", Path(source).stem)), design=design,
                      n_samples=n_samples, seed=seed, base_params=base, side=side, sex=sex, substeps=substeps,
                      parameters=axes, experiments=exps, metrics=tuple(m for m in METRIC_GROUPS if m in include),
                      window_phases=tuple(sorted(set(window))), trajectories=traj, trajectory_every=every,
                      run=run, text=text)
    check_windows(cfg)
    return cfg


def _parse_run(run: dict, source: str) -> RunSettings:
    _no_unknown(run, ("x64", "chunk_size", "max_chunk_size", "memory_fraction", "memory_limit_gb"), source, "run")
    x64 = run.get("x64", False)
    if not isinstance(x64, bool):
        raise _err(source, "run.x64", "expected true or false")
    chunk = run.get("chunk_size", "auto")
    if chunk == "auto":
        chunk = None
    else:
        chunk = _int(chunk, source, "run.chunk_size")
    max_chunk = _int(run["max_chunk_size"], source, "run.max_chunk_size") if "max_chunk_size" in run else None
    frac = _number(run.get("memory_fraction", 0.6), source, "run.memory_fraction")
    if not 0.0 < frac <= 0.95:
        raise _err(source, "run.memory_fraction", f"{frac}: expected a fraction in (0, 0.95]")
    limit = None
    if "memory_limit_gb" in run:
        gb = _number(run["memory_limit_gb"], source, "run.memory_limit_gb")
        if gb <= 0:
            raise _err(source, "run.memory_limit_gb", f"{gb}: must be > 0")
        limit = int(gb * 2**30)
    return RunSettings(x64=x64, chunk_size=chunk, max_chunk_size=max_chunk, memory_fraction=frac,
                       memory_limit_bytes=limit)


def _parse_parameters(table: dict, design: str, source: str, base_path: str | None) -> tuple[ParamAxis, ...]:
    from coexos_id.model import params as params_lib
    if not table:
        raise _err(source, "parameters", 'no parameters to sweep; add e.g. '
                   '"sliders.P3.stiffness_n_per_m" = { range = [50.0, 600.0], unit = "N/m" }')
    try:
        base = params_lib.load(base_path) if base_path else params_lib.default_params()
    except params_lib.ParameterError as e:
        raise _err(source, "sweep.base_params", str(e)) from None
    known = params_lib.flat_names(base)
    axes = []
    for name, entry in table.items():
        key = f'parameters."{name}"'
        if name not in known:
            close = [n for n in known if name.split(".")[-1] == n.split(".")[-1]][:4]
            hint = f" (did you mean {close}?)" if close else ""
            raise _err(source, key, f"unknown parameter{hint}; `coexos-id params --list` lists every name")
        if not isinstance(entry, dict):
            raise _err(source, key, f'expected {{ range = [lo, hi], unit = "{params_lib.unit_of(name)}" }} '
                       f'or {{ values = [...], unit = "..." }}')
        _no_unknown(entry, ("range", "values", "unit", "steps", "scale"), source, key)
        want = params_lib.unit_of(name)
        unit = entry.get("unit")
        if unit is None:
            raise _err(source, f"{key}.unit", f'missing; this parameter is in {want!r} (write unit = "{want}")')
        if unit != want:
            hint = params_lib._UNIT_HINTS.get(unit, "")
            raise _err(source, f"{key}.unit", f"{unit!r} given, the parameter is in {want!r}"
                       + (f": {hint}" if hint else "; convert the numbers to SI"))
        has_range, has_values = "range" in entry, "values" in entry
        if has_range == has_values:
            raise _err(source, key, "give exactly one of `range = [lo, hi]` and `values = [...]`")
        scale = entry.get("scale", "linear")
        if scale not in ("linear", "log"):
            raise _err(source, f"{key}.scale", f"{scale!r}: choose \"linear\" or \"log\"")
        if has_values:
            vals = entry["values"]
            if not isinstance(vals, list) or not vals:
                raise _err(source, f"{key}.values", "empty list; give at least one value")
            vals = tuple(_number(v, source, f"{key}.values[{i}]") for i, v in enumerate(vals))
            if len(set(vals)) != len(vals):
                raise _err(source, f"{key}.values", "repeated values")
            for opt in ("steps", "scale"):
                if opt in entry:
                    raise _err(source, f"{key}.{opt}", "applies to ranges only")
            checks = [(f"{key}.values[{i}]", v) for i, v in enumerate(vals)]
            axis = ParamAxis(name, unit, values=vals)
        else:
            rng = entry["range"]
            if not isinstance(rng, list) or len(rng) != 2:
                raise _err(source, f"{key}.range", f"{rng!r}: expected [lo, hi]")
            lo, hi = (_number(v, source, f"{key}.range[{i}]") for i, v in enumerate(rng))
            if lo > hi:
                raise _err(source, f"{key}.range", f"lo = {lo:g} > hi = {hi:g}; write [lo, hi] in increasing order")
            if lo == hi:
                raise _err(source, f"{key}.range", f"empty range [{lo:g}, {hi:g}]; to fix a value use "
                           f"values = [{lo:g}] (or set it in the base parameter file)")
            if scale == "log" and lo <= 0:
                raise _err(source, f"{key}.scale", f"a log scale needs lo > 0 (lo = {lo:g})")
            steps = 0
            if design == "grid":
                if "steps" not in entry:
                    raise _err(source, f"{key}.steps", "a grid design needs the number of points of each range")
                steps = _int(entry["steps"], source, f"{key}.steps", lo=2)
            elif "steps" in entry:
                raise _err(source, f"{key}.steps", f"applies to grid designs only (this is a {design} design)")
            checks = [(f"{key}.range[0]", lo), (f"{key}.range[1]", hi)]
            axis = ParamAxis(name, unit, lo=lo, hi=hi, steps=steps, log=scale == "log")
        (spec,) = params_lib.specs_of([name], base)
        for where, v in checks:
            if not spec.lo <= v <= spec.hi:
                raise _err(source, where, f"{v:g} {want} is outside the physical range [{spec.lo:g}, {spec.hi:g}] "
                           f"{want}; keep the sweep inside it")
        axes.append(axis)
    return tuple(axes)


_EXPERIMENT_KEYS = ("name", "label", "seconds", "plane_deg", "elbow_deg", "released", "locked", "strapped",
                    "phi_start_deg", "phi_peak_deg", "speed_deg_s", "hold_s", "settle_s")


def _parse_experiments(entries, source: str) -> tuple[ExperimentEntry, ...]:
    from coexos_id.experiments import protocol
    if entries is None:
        raise _err(source, "experiments", 'no experiment; add [[experiments]] with name = "I" (I-IV)')
    if not isinstance(entries, list) or not entries:
        raise _err(source, "experiments", "expected one or more [[experiments]] tables")
    out, labels = [], set()
    for k, e in enumerate(entries):
        key = f"experiments[{k}]"
        if not isinstance(e, dict):
            raise _err(source, key, "expected a table")
        _no_unknown(e, _EXPERIMENT_KEYS, source, key)
        name = e.get("name")
        if name not in protocol.EXPERIMENTS:
            raise _err(source, f"{key}.name",
                       f"{name!r}: unknown experiment; choose one of {list(protocol.EXPERIMENTS)}")
        label = e.get("label", name)
        if not isinstance(label, str) or not _LABEL_RE.match(label):
            raise _err(source, f"{key}.label", f"{label!r}: use letters, digits, '_' and '-'")
        if label in labels:
            raise _err(source, f"{key}.label", f"{label!r} is used twice; give each experiment its own label")
        labels.add(label)
        opts = {}
        for field, v in e.items():
            if field in ("name", "label", "seconds"):
                continue
            if field in ("locked", "strapped"):
                if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                    raise _err(source, f"{key}.{field}", "expected a list of names")
                v = tuple(v)
            elif field == "released":
                if not isinstance(v, bool):
                    raise _err(source, f"{key}.released", "expected true or false")
            else:
                v = _number(v, source, f"{key}.{field}")
            opts[field] = v
        seconds = e.get("seconds")
        if seconds is not None:
            seconds = _number(seconds, source, f"{key}.seconds")
            if seconds <= 0:
                raise _err(source, f"{key}.seconds", f"{seconds}: must be > 0")
        entry = ExperimentEntry(label, name, tuple(sorted(opts.items())), seconds)
        try:
            entry.spec()
        except (ValueError, TypeError) as err:
            raise _err(source, key, f"{err}") from None
        out.append(entry)
    return tuple(out)


def check_windows(cfg: SweepConfig, dt: float = 1e-3) -> None:
    """Every experiment must have logged samples inside the metric window within its horizon."""
    from coexos_id.experiments import protocol
    for k, e in enumerate(cfg.experiments):
        _, _, phase = protocol.reference(e.spec(), dt)
        n = len(phase) if e.seconds is None else min(len(phase), int(round(e.seconds / dt)))
        n_log = n // cfg.substeps
        if n_log < 2:
            raise _err(cfg.source, f"experiments[{k}].seconds",
                       f"the trial has {n_log} logged sample(s); lengthen it or lower sweep.substeps")
        logged = phase[: n_log * cfg.substeps: cfg.substeps]
        if not np.isin(logged, cfg.window_phases).any():
            raise _err(cfg.source, f"experiments[{k}]", f"no logged sample of the metric window (phases "
                       f"{list(cfg.window_phases)}) within the horizon ({n * dt:g} s); lengthen `seconds` or "
                       f"set metrics.window_phases")


# ---------------------------------------------------------------------------
# Design

def design(cfg: SweepConfig) -> np.ndarray:
    """The sample points, (n_total, n_parameters) in SI, columns in ``cfg.names`` order (deterministic)."""
    from scipy.stats import qmc
    axes = cfg.parameters
    lists = [a for a in axes if a.is_list]
    ranges = [a for a in axes if not a.is_list]

    def scale(a: ParamAxis, u: np.ndarray) -> np.ndarray:
        if a.log:
            return a.lo * (a.hi / a.lo) ** u
        return a.lo + (a.hi - a.lo) * u

    if cfg.design == "grid":
        pts = [np.array(a.values) if a.is_list else scale(a, np.linspace(0.0, 1.0, a.steps)) for a in axes]
        grid = np.meshgrid(*pts, indexing="ij")
        out = np.stack([g.ravel() for g in grid], axis=1)
    else:
        d = len(ranges)
        if cfg.design == "lhs":
            u = qmc.LatinHypercube(d, rng=cfg.seed).random(cfg.n_samples)
        else:
            u = qmc.Sobol(d, scramble=True, rng=cfg.seed).random_base2(int(math.log2(cfg.n_samples)))
        cont = np.stack([scale(a, u[:, i]) for i, a in enumerate(ranges)], axis=1)
        combos = list(itertools.product(*[a.values for a in lists])) or [()]
        out = np.empty((len(combos) * cfg.n_samples, len(axes)))
        ri = [i for i, a in enumerate(axes) if not a.is_list]
        li = [i for i, a in enumerate(axes) if a.is_list]
        for c, combo in enumerate(combos):
            rows = slice(c * cfg.n_samples, (c + 1) * cfg.n_samples)
            out[rows, ri] = cont
            for j, v in zip(li, combo):
                out[rows, j] = v
    # Ranges are closed: guard against rounding of the log scale.
    for i, a in enumerate(axes):
        if not a.is_list:
            out[:, i] = np.clip(out[:, i], a.lo, a.hi)
    return out


def n_total(cfg: SweepConfig) -> int:
    lists = math.prod(len(a.values) for a in cfg.parameters if a.is_list)
    if cfg.design == "grid":
        return lists * math.prod(a.steps for a in cfg.parameters if not a.is_list)
    return lists * cfg.n_samples
