"""Logged experiments: the dataset manifest, trial loading and validation.

A dataset is a directory (``datasets/README.md`` is the authoritative schema)::

    DATASET/manifest.json          participants and trials
    DATASET/trials/<trial>.parquet one file per trial (``coexos_id.data.trialio`` format)

:func:`validate` collects *every* problem of a dataset -- manifest fields,
missing or extra channels, non-finite values, time that is not strictly
increasing, a sample rate that disagrees with the manifest, values outside the
physical ranges, unit mistakes, manifest/file disagreement -- each with the
file, column and rows.  :func:`load` validates and returns a :class:`Dataset`
whose trials are plain NumPy arrays with typed, frozen metadata.

Rows are counted from 0 (the first data row of the Parquet file is row 0).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import types
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from coexos_id.data import trialio
from coexos_id.model import names

MANIFEST = "manifest.json"
FORMAT = "coexos-id/dataset"
FORMAT_VERSION = 1
SIDES, SEXES = names.SIDES, names.SEXES
EXPERIMENTS = ("I", "II", "III", "IV")

# Sample-rate agreement between the manifest and the time column (relative),
# and the spacing beyond which a step in time counts as a gap (in samples).
RATE_TOLERANCE = 0.01
GAP_SAMPLES = 1.5
MIN_ROWS = 10
MAX_SAMPLE_RATE_HZ = 10_000.0

# Margins on the physical ranges for sensor noise and calibration error.
ANGLE_MARGIN_RAD = math.radians(5.0)
DISPLACEMENT_MARGIN_M = 5e-3
TORQUE_LIMIT_NM = 200.0        # above any torque the drives can produce (Table 3 drives, HD gears)
CURRENT_LIMIT_A = 50.0
FORCE_LIMIT_N = 1000.0

PARTICIPANT_REQUIRED = ("id", "side", "sex", "height_m", "weight_kg", "l0_m")
# Optional measured set-up of a participant: flat parameter name of each.
PARTICIPANT_OPTIONAL = {
    "upper_arm_length_m": "arm.upper_arm_length_m",
    "forearm_length_m": "arm.forearm_length_m",
    "hand_length_m": "arm.hand_length_m",
    "d0_m": "geometry.d0_m",
    "upper_arm_strap_m": "geometry.upper_arm_strap_m",
    "forearm_strap_m": "geometry.forearm_strap_m",
}
TRIAL_REQUIRED = ("id", "participant", "experiment", "plane_deg", "elbow_deg", "locked", "strapped",
                  "sample_rate_hz", "file")
# Optional: protocol timing (``protocol.TrialSpec`` fields), acquisition streams, free text.
PROTOCOL_FIELDS = ("phi_start_deg", "phi_peak_deg", "speed_deg_s", "hold_s", "settle_s")
TRIAL_OPTIONAL = ("protocol", "streams", "notes")
STREAM_FIELDS = ("columns", "delay_s", "method", "reliable")
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class DatasetError(trialio.TrialFileError):
    """A dataset that cannot be used; ``problems`` lists every problem found."""

    def __init__(self, problems: list["Problem"], root: Path | None = None):
        self.problems = list(problems)
        head = f"{root}: " if root else ""
        shown = "\n  ".join(str(p) for p in self.problems[:20])
        more = f"\n  ... and {len(self.problems) - 20} more" if len(self.problems) > 20 else ""
        super().__init__(f"{head}{len(self.problems)} problem(s); run `coexos-id validate` for the full list:"
                         f"\n  {shown}{more}")


@dataclasses.dataclass(frozen=True)
class Problem:
    """One problem: the file, the field or column, the rows (0-based) and what is wrong."""
    file: str
    message: str
    column: str | None = None
    rows: tuple[int, ...] = ()
    n_rows: int = 0               # rows affected in all (``rows`` holds the first few)

    def __str__(self) -> str:
        where = [self.file]
        if self.column:
            where.append(self.column if self.file.endswith(".json") else f"column {self.column}")
        if self.rows:
            where.append(_rows_text(self.rows, self.n_rows))
        return ": ".join([", ".join(where), self.message])


def _rows_text(rows: tuple[int, ...], n: int) -> str:
    runs, start = [], rows[0]
    for a, b in zip(rows, rows[1:] + (None,)):
        if b != a + 1:
            runs.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    more = n - len(rows)
    return ("row " if n == 1 else "rows ") + ", ".join(runs) + (f" (+{more} more)" if more > 0 else "")


def _rows_problem(file: str, column: str, mask: np.ndarray, message: str, limit: int = 8) -> Problem:
    idx = np.flatnonzero(mask)
    return Problem(file, message, column, tuple(int(i) for i in idx[:limit]), int(idx.size))


# ---------------------------------------------------------------------------
# Typed metadata

@dataclasses.dataclass(frozen=True)
class ParticipantInfo:
    id: str
    side: str
    sex: str
    height_m: float
    weight_kg: float
    l0_m: float
    upper_arm_length_m: float | None = None
    forearm_length_m: float | None = None
    hand_length_m: float | None = None
    d0_m: float | None = None
    upper_arm_strap_m: float | None = None
    forearm_strap_m: float | None = None

    def measured(self) -> dict[str, float]:
        """Measured quantities as ``{flat parameter name: value}`` (l0 and the optional set-up)."""
        out = {"shoulder.l0_m": self.l0_m}
        for field, flat in PARTICIPANT_OPTIONAL.items():
            v = getattr(self, field)
            if v is not None:
                out[flat] = v
        return out

    def base_params(self):
        """Parameters of this participant before any fit: defaults scaled to the anthropometrics,
        with the measured l0, segment lengths and set-up written in."""
        from coexos_id.model import params
        base = params.default_params(self.height_m, self.weight_kg, self.sex, self.l0_m)
        flat = self.measured()
        if self.forearm_length_m is not None and self.forearm_strap_m is None:
            # default strap position follows the forearm length (params.default_params)
            flat["geometry.forearm_strap_m"] = 0.6 * self.forearm_length_m
        return params.from_flat(flat, base, f"participant {self.id}")


@dataclasses.dataclass(frozen=True)
class StreamInfo:
    """One acquisition path of a trial: its columns and the delay the importer estimated.

    ``delay_s``: the delay still present in the file (a sample stamped ``t`` holds
    the value at ``t - delay_s``), ``None`` if unknown; importers write only
    reliable estimates here (``datasets_align``), indicative ones go to the
    trial file's ``time_alignment`` metadata.
    """
    columns: tuple[str, ...]
    delay_s: float | None = None
    method: str = ""
    reliable: bool = False

    def to_json(self) -> dict:
        d = {"columns": list(self.columns)}
        if self.delay_s is not None:
            d.update(delay_s=self.delay_s, method=self.method, reliable=self.reliable)
        return d


@dataclasses.dataclass(frozen=True)
class TrialInfo:
    id: str
    participant: str
    experiment: str
    plane_deg: float
    elbow_deg: float
    locked: tuple[str, ...]
    strapped: tuple[str, ...]
    sample_rate_hz: float
    file: str
    protocol: types.MappingProxyType = dataclasses.field(default_factory=lambda: types.MappingProxyType({}))
    streams: types.MappingProxyType = dataclasses.field(default_factory=lambda: types.MappingProxyType({}))
    notes: str = ""

    def delay_of(self, column: str) -> float:
        """Reliable delay [s] of the stream holding ``column`` (0 if none was estimated or reliable)."""
        for st in self.streams.values():
            if column in st.columns and st.reliable and st.delay_s is not None:
                return st.delay_s
        return 0.0

    def spec(self):
        """The trial as a ``protocol.TrialSpec`` (condition and, for simulated trials, the timing)."""
        from coexos_id.experiments import protocol
        return protocol.TrialSpec(experiment=self.experiment, plane_deg=self.plane_deg, elbow_deg=self.elbow_deg,
                                  locked=self.locked, strapped=self.strapped, **dict(self.protocol))

    def condition(self):
        return self.spec().condition()


@dataclasses.dataclass(frozen=True)
class Manifest:
    participants: tuple[ParticipantInfo, ...]
    trials: tuple[TrialInfo, ...]
    name: str = ""
    description: str = ""

    def participant(self, pid: str) -> ParticipantInfo:
        for p in self.participants:
            if p.id == pid:
                return p
        raise KeyError(f"no participant {pid!r}; the manifest has {[p.id for p in self.participants]}")

    def trial(self, tid: str) -> TrialInfo:
        for t in self.trials:
            if t.id == tid:
                return t
        raise KeyError(f"no trial {tid!r}; the manifest has {[t.id for t in self.trials]}")

    def trials_of(self, pid: str) -> tuple[TrialInfo, ...]:
        return tuple(t for t in self.trials if t.participant == pid)

    def to_json(self) -> dict:
        def clean(obj):
            d = {}
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                if f.name == "streams":
                    v = {k: st.to_json() for k, st in v.items()}
                elif isinstance(v, types.MappingProxyType):
                    v = dict(v)
                if isinstance(v, tuple):
                    v = list(v)
                if v is None or (f.name in TRIAL_OPTIONAL and not v):
                    continue
                d[f.name] = v
            return d
        return {"format": FORMAT, "version": FORMAT_VERSION, "name": self.name, "description": self.description,
                "participants": [clean(p) for p in self.participants], "trials": [clean(t) for t in self.trials]}


@dataclasses.dataclass(frozen=True)
class Trial:
    """One loaded trial: read-only NumPy arrays in SI, and its metadata."""
    info: TrialInfo
    participant: ParticipantInfo
    time_s: np.ndarray              # (T,)
    angles_rad: np.ndarray          # (T, 5) R1-R5
    torques_nm: np.ndarray          # (T, 5) R1-R5
    d_m: np.ndarray                 # (T, 3) d1-d3
    optional: types.MappingProxyType  # further channels present in the file, by column name
    file_meta: types.MappingProxyType

    @property
    def n_samples(self) -> int:
        return int(self.time_s.size)

    def channel(self, column: str) -> np.ndarray:
        """Any column by its schema name."""
        if column == trialio.TIME:
            return self.time_s
        for cols, arr in ((trialio.ANGLES, self.angles_rad), (trialio.TORQUES, self.torques_nm),
                          (trialio.DISPLACEMENTS, self.d_m)):
            if column in cols:
                return arr[:, cols.index(column)]
        if column in self.optional:
            return self.optional[column]
        raise KeyError(f"trial {self.info.id} has no column {column!r}")


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True)
class Dataset:
    root: Path
    manifest: Manifest

    def trial(self, tid: str) -> Trial:
        info = self.manifest.trial(tid)
        path = self.root / info.file
        cols, meta = trialio.read_trial(path)
        return Trial(info=info, participant=self.manifest.participant(info.participant),
                     time_s=_frozen(cols[trialio.TIME]),
                     angles_rad=_frozen(np.stack([cols[c] for c in trialio.ANGLES], axis=1)),
                     torques_nm=_frozen(np.stack([cols[c] for c in trialio.TORQUES], axis=1)),
                     d_m=_frozen(np.stack([cols[c] for c in trialio.DISPLACEMENTS], axis=1)),
                     optional=types.MappingProxyType({c: _frozen(v) for c, v in cols.items()
                                                      if c not in trialio.REQUIRED}),
                     file_meta=types.MappingProxyType(meta))

    def trials(self, participant: str | None = None) -> Iterator[Trial]:
        for t in self.manifest.trials:
            if participant is None or t.participant == participant:
                yield self.trial(t.id)


def load(root: str | os.PathLike, *, validate_files: bool = True) -> Dataset:
    """Read and validate a dataset; raises :class:`DatasetError` listing every problem."""
    root = Path(root)
    manifest, problems = read_manifest(root)
    if validate_files and manifest is not None:
        problems += _check_files(root, manifest)
    if problems or manifest is None:
        raise DatasetError(problems, root)
    return Dataset(root, manifest)


def validate(root: str | os.PathLike) -> list[Problem]:
    """Every problem of the dataset at ``root`` (empty list: valid)."""
    root = Path(root)
    manifest, problems = read_manifest(root)
    if manifest is not None:
        problems += _check_files(root, manifest)
    return problems


# ---------------------------------------------------------------------------
# Manifest

_UNIT_FIXES = {"_cm": ("_m", "divide by 100"), "_mm": ("_m", "divide by 1000"), "_g": ("_kg", "divide by 1000"),
               "_deg": ("_rad", "multiply by pi/180"), "_ms": ("_s", "divide by 1000"),
               "_lb": ("_kg", "multiply by 0.4536"), "_in": ("_m", "multiply by 0.0254")}


def _unit_hint(key: str, known: tuple[str, ...]) -> str:
    for bad, (good, how) in _UNIT_FIXES.items():
        if key.endswith(bad):
            cand = key[: -len(bad)] + good
            if cand in known:
                return f" (wrong unit: the schema wants {cand!r} in SI: {how})"
    return ""


def read_manifest(root: Path) -> tuple[Manifest | None, list[Problem]]:
    """Parse ``root/manifest.json`` -> (manifest or None, problems of the manifest itself)."""
    path = root / MANIFEST
    where = str(path)
    if not root.is_dir():
        return None, [Problem(str(root), "no such dataset directory")]
    if not path.is_file():
        hint = ""
        if (root / "dataset" / MANIFEST).is_file():
            hint = f"; did you mean {root / 'dataset'}? (simulate-cohort writes the dataset there)"
        return None, [Problem(where, f"missing: a dataset needs {MANIFEST} (see datasets/README.md){hint}")]
    try:
        doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError, RecursionError) as e:
        return None, [Problem(where, f"not valid JSON ({e})")]
    except OSError as e:
        return None, [Problem(where, f"cannot be read ({e.strerror or e})")]
    if not isinstance(doc, dict):
        return None, [Problem(where, "expected a JSON object with 'participants' and 'trials'")]
    problems = []
    if doc.get("format") != FORMAT:
        problems.append(Problem(where, f"'format' is {doc.get('format')!r}, expected {FORMAT!r}", "format"))
    if doc.get("version") != FORMAT_VERSION:
        problems.append(Problem(where, f"'version' is {doc.get('version')!r}; this coexos-id reads version "
                                       f"{FORMAT_VERSION}", "version"))
    extra = sorted(set(doc) - {"format", "version", "name", "description", "participants", "trials"})
    if extra:
        problems.append(Problem(where, f"unknown top-level field(s) {extra}"))
    parts, trials = doc.get("participants"), doc.get("trials")
    if not isinstance(parts, list):
        problems.append(Problem(where, "'participants' must be a list of objects", "participants"))
        parts = []
    if not isinstance(trials, list):
        problems.append(Problem(where, "'trials' must be a list of objects", "trials"))
        trials = []
    participants = []
    for k, entry in enumerate(parts):
        p, probs = parse_participant(entry, f"participants[{k}]", where)
        problems += probs
        if p is not None:
            participants.append(p)
    ids = [e.get("id") for e in parts if isinstance(e, dict) and isinstance(e.get("id"), str)]
    for dup in sorted({i for i in ids if ids.count(i) > 1}):
        problems.append(Problem(where, f"participant id {dup!r} appears {ids.count(dup)} times", "participants"))
    sides = {p.id: p.side for p in participants}
    tlist = []
    for k, entry in enumerate(trials):
        t, probs = parse_trial(entry, f"trials[{k}]", where, sides)
        problems += probs
        if t is not None:
            tlist.append(t)
    tids = [e.get("id") for e in trials if isinstance(e, dict) and isinstance(e.get("id"), str)]
    for dup in sorted({i for i in tids if tids.count(i) > 1}):
        problems.append(Problem(where, f"trial id {dup!r} appears {tids.count(dup)} times", "trials"))
    files = [e.get("file") for e in trials if isinstance(e, dict) and isinstance(e.get("file"), str)]
    for dup in sorted({f for f in files if files.count(f) > 1}):
        problems.append(Problem(where, f"file {dup!r} is listed by {files.count(dup)} trials", "trials"))
    name = doc.get("name", "")
    desc = doc.get("description", "")
    return Manifest(tuple(participants), tuple(tlist), name if isinstance(name, str) else "",
                    desc if isinstance(desc, str) else ""), problems


def _reject_constant(c: str):
    raise ValueError(f"{c} is not a valid JSON number")


def is_number(v: Any) -> bool:
    """A finite JSON number (not a bool, not an int too large for a float)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _number(entry: dict, key: str, loc: str, where: str, problems: list, lo: float, hi: float,
            what: str) -> float | None:
    v = entry.get(key)
    if not is_number(v):
        problems.append(Problem(where, f"{key} = {v!r} is not a finite number", f"{loc}.{key}"))
        return None
    if not lo <= v <= hi:
        problems.append(Problem(where, f"{key} = {v:g} is outside {lo:g}-{hi:g} ({what})", f"{loc}.{key}"))
        return None
    return float(v)


def parse_participant(entry: Any, loc: str, where: str) -> tuple[ParticipantInfo | None, list[Problem]]:
    if not isinstance(entry, dict):
        return None, [Problem(where, "expected an object", loc)]
    problems: list[Problem] = []
    pid = entry.get("id")
    if isinstance(pid, str) and _ID.match(pid):
        loc = f"participant {pid}"
    else:
        problems.append(Problem(where, f"id {pid!r}: give a short name of letters, digits, '_', '-', '.'",
                                f"{loc}.id"))
    known = PARTICIPANT_REQUIRED + tuple(PARTICIPANT_OPTIONAL)
    for key in sorted(set(entry) - set(known)):
        problems.append(Problem(where, f"unknown field {key!r}{_unit_hint(key, known)}", loc))
    for key in PARTICIPANT_REQUIRED:
        if key not in entry:
            problems.append(Problem(where, f"missing field {key!r}", loc))
    side, sex = entry.get("side"), entry.get("sex")
    if "side" in entry and side not in SIDES:
        problems.append(Problem(where, f"side {side!r} must be one of {SIDES}", f"{loc}.side"))
    if "sex" in entry and sex not in SEXES:
        problems.append(Problem(where, f"sex {sex!r} must be one of {SEXES} (selects de Leva's table)",
                                f"{loc}.sex"))
    vals = {}
    if "height_m" in entry:
        v = entry["height_m"]
        hint = " -- looks like centimetres; give metres" if isinstance(v, (int, float)) and 100 <= v <= 230 else ""
        vals["height_m"] = _number(entry, "height_m", loc, where, problems, 1.0, 2.3, "stature in metres" + hint)
    if "weight_kg" in entry:
        vals["weight_kg"] = _number(entry, "weight_kg", loc, where, problems, 25.0, 250.0, "body mass in kg")
    if "l0_m" in entry:
        v = entry["l0_m"]
        hint = " -- looks like millimetres; give metres" if isinstance(v, (int, float)) and 100 <= v <= 300 else ""
        vals["l0_m"] = _number(entry, "l0_m", loc, where, problems, *_param_range("shoulder.l0_m"),
                               "|SG| at phi = 0, metres" + hint)
    for key, flat in PARTICIPANT_OPTIONAL.items():
        if key in entry:
            v = entry[key]
            hint = " -- looks like millimetres; give metres" if isinstance(v, (int, float)) and v >= 10 else ""
            vals[key] = _number(entry, key, loc, where, problems, *_param_range(flat), "metres" + hint)
    if problems:
        return None, problems
    return ParticipantInfo(id=pid, side=side, sex=sex, **vals), problems


def _param_range(flat: str) -> tuple[float, float]:
    """Physical bounds of a parameter, from ``params`` (the one place they are written)."""
    return _param_bounds()[flat]


@functools.lru_cache(maxsize=1)
def _param_bounds() -> dict[str, tuple[float, float]]:
    from coexos_id.model import params
    # params has no public accessor for its bounds yet (asked of the lead); read its table.
    return {n: (spec.lo, spec.hi) for n, _, spec, _ in params._flat_entries(params.default_params())}  # noqa: SLF001


def parse_trial(entry: Any, loc: str, where: str, sides: dict[str, str]) -> tuple[TrialInfo | None, list[Problem]]:
    if not isinstance(entry, dict):
        return None, [Problem(where, "expected an object", loc)]
    problems: list[Problem] = []
    tid = entry.get("id")
    if isinstance(tid, str) and _ID.match(tid):
        loc = f"trial {tid}"
    else:
        problems.append(Problem(where, f"id {tid!r}: give a short name of letters, digits, '_', '-', '.'",
                                f"{loc}.id"))
    known = TRIAL_REQUIRED + TRIAL_OPTIONAL
    for key in sorted(set(entry) - set(known)):
        problems.append(Problem(where, f"unknown field {key!r}{_unit_hint(key, known)}", loc))
    for key in TRIAL_REQUIRED:
        if key not in entry:
            problems.append(Problem(where, f"missing field {key!r}", loc))
    pid = entry.get("participant")
    if "participant" in entry and pid not in sides:
        problems.append(Problem(where, f"unknown participant {pid!r}; add it to 'participants' "
                                       f"(known: {sorted(sides)})", f"{loc}.participant"))
    exp = entry.get("experiment")
    if "experiment" in entry and exp not in EXPERIMENTS:
        problems.append(Problem(where, f"experiment {exp!r} must be one of {EXPERIMENTS}", f"{loc}.experiment"))
    vals = {}
    if "plane_deg" in entry:
        vals["plane_deg"] = _number(entry, "plane_deg", loc, where, problems, -30.0, 135.0,
                                    "plane of elevation, degrees (R1 range)")
    if "elbow_deg" in entry:
        vals["elbow_deg"] = _number(entry, "elbow_deg", loc, where, problems, 30.0, 180.0,
                                    "elbow angle alpha, degrees, 180 = extended")
    if "sample_rate_hz" in entry:
        vals["sample_rate_hz"] = _number(entry, "sample_rate_hz", loc, where, problems, 1e-3, MAX_SAMPLE_RATE_HZ,
                                         "Hz")
    for key, allowed in (("locked", names.PASSIVE_JOINTS), ("strapped", names.CUFFS)):
        v = entry.get(key)
        if key not in entry:
            continue
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            problems.append(Problem(where, f"{key} must be a list of names from {allowed}", f"{loc}.{key}"))
        elif bad := [x for x in v if x not in allowed] or [x for x in set(v) if v.count(x) > 1]:
            problems.append(Problem(where, f"{key}: {bad} not allowed (names from {allowed}, each once)",
                                    f"{loc}.{key}"))
        else:
            vals[key] = tuple(x for x in allowed if x in v)
    f = entry.get("file")
    if "file" in entry:
        if not isinstance(f, str) or not f.endswith(".parquet"):
            problems.append(Problem(where, f"file {f!r}: give the trial file's path relative to the dataset, "
                                           f"ending in .parquet", f"{loc}.file"))
        elif Path(f).is_absolute() or ".." in Path(f).parts or "\\" in f:
            problems.append(Problem(where, f"file {f!r} must be a relative path inside the dataset "
                                           f"(forward slashes, no '..')", f"{loc}.file"))
    proto = entry.get("protocol", {})
    if not isinstance(proto, dict) or set(proto) - set(PROTOCOL_FIELDS) or not all(
            is_number(v) for v in proto.values()):
        problems.append(Problem(where, f"protocol must be an object of numbers with keys from {PROTOCOL_FIELDS}",
                                f"{loc}.protocol"))
        proto = {}
    streams, probs = _streams(entry.get("streams", {}), f"{loc}.streams", where)
    problems += probs
    notes = entry.get("notes", "")
    if not isinstance(notes, str):
        problems.append(Problem(where, "notes must be a string", f"{loc}.notes"))
    if problems:
        return None, problems
    info = TrialInfo(id=tid, participant=pid, experiment=exp, file=f,
                     protocol=types.MappingProxyType(dict(proto)),
                     streams=types.MappingProxyType(streams), notes=notes, **vals)
    try:
        info.spec()
    except (ValueError, TypeError) as e:
        return None, [Problem(where, f"not a valid trial: {e}", loc)]
    return info, []


def _streams(doc: Any, loc: str, where: str) -> tuple[dict[str, StreamInfo], list[Problem]]:
    if not isinstance(doc, dict):
        return {}, [Problem(where, "streams must be an object {stream name: {columns, delay_s, ...}}", loc)]
    out, problems, seen = {}, [], {}
    for name, st in doc.items():
        sloc = f"{loc}.{name}"
        if not isinstance(st, dict):
            problems.append(Problem(where, "expected an object with 'columns'", sloc))
            continue
        if extra := sorted(set(st) - set(STREAM_FIELDS)):
            problems.append(Problem(where, f"unknown field(s) {extra}; known: {STREAM_FIELDS}", sloc))
        cols = st.get("columns")
        if not isinstance(cols, list) or not cols or not all(isinstance(c, str) for c in cols):
            problems.append(Problem(where, "columns must be a non-empty list of schema column names", sloc))
            continue
        if bad := [c for c in cols if c not in trialio.COLUMNS or c == trialio.TIME]:
            problems.append(Problem(where, f"{bad} are not data columns of the schema", sloc))
        for c in cols:
            if c in seen:
                problems.append(Problem(where, f"column {c} is in streams {seen[c]!r} and {name!r}; "
                                               f"a column has one clock", sloc))
            seen[c] = name
        delay = st.get("delay_s")
        if delay is not None and (not is_number(delay) or abs(delay) > 10.0):
            problems.append(Problem(where, f"delay_s = {delay!r} must be a number of seconds (|delay| <= 10)", sloc))
            continue
        method, reliable = st.get("method", ""), st.get("reliable", False)
        if not isinstance(method, str) or not isinstance(reliable, bool):
            problems.append(Problem(where, "method must be a string and reliable true/false", sloc))
            continue
        out[name] = StreamInfo(tuple(cols), None if delay is None else float(delay), method, reliable)
    return out, problems


# ---------------------------------------------------------------------------
# Trial files

@functools.lru_cache(maxsize=1)
def channel_ranges() -> dict[str, tuple[float, float, str]]:
    """Column -> (lo, hi, why): the physical range each channel may take, margins included.

    Joint ranges come from the MJCF (``models/coexos.xml``, the one place they
    are written; the left arm's mirrored model keeps them).
    """
    from coexos_id.model import build as model
    m = model.base_model("right")
    rng = {n: tuple(float(x) for x in m.jnt_range[m.joint(n).id]) for n in names.ACTIVE_JOINTS + names.SLIDERS}
    out = {}
    for j in names.ACTIVE_JOINTS:
        lo, hi = rng[j]
        why = (f"{j} range {math.degrees(lo):.0f} to {math.degrees(hi):.0f} deg "
               f"+ {math.degrees(ANGLE_MARGIN_RAD):.0f} deg margin")
        for c in (f"angle_{j}_rad", f"ref_{j}_rad"):
            out[c] = (lo - ANGLE_MARGIN_RAD, hi + ANGLE_MARGIN_RAD, why)
        out[f"torque_{j}_nm"] = (-TORQUE_LIMIT_NM, TORQUE_LIMIT_NM, "beyond what the drives can produce")
        out[f"current_{j}_a"] = (-CURRENT_LIMIT_A, CURRENT_LIMIT_A, "beyond the motors' peak current")
    for k, s in enumerate(names.SLIDERS):
        lo, hi = rng[s]
        out[f"d{k + 1}_m"] = (lo - DISPLACEMENT_MARGIN_M, hi + DISPLACEMENT_MARGIN_M,
                              f"{s} range {lo * 1e3:.0f} to {hi * 1e3:.0f} mm "
                              f"+ {DISPLACEMENT_MARGIN_M * 1e3:.0f} mm margin")
    for c in names.CUFFS:
        for a in "xyz":
            out[f"force_{c}_{a}_n"] = (-FORCE_LIMIT_N, FORCE_LIMIT_N, "beyond what a strapped arm can bear")
    return out


# Column-name mistakes: (pattern, schema column template, conversion).
_UNIT_MISTAKES = (
    (re.compile(r"^time_ms$"), "time_s", "divide by 1000"),
    (re.compile(r"^time_us$"), "time_s", "divide by 1e6"),
    (re.compile(r"^(angle|ref)_(r[1-5])_deg$"), r"\1_\2_rad", "multiply by pi/180"),
    (re.compile(r"^torque_(r[1-5])_n_?mm$"), r"torque_\1_nm", "divide by 1000"),
    (re.compile(r"^d([1-4])_mm$"), r"d\1_m", "divide by 1000"),
    (re.compile(r"^d([1-4])_cm$"), r"d\1_m", "divide by 100"),
    (re.compile(r"^current_(r[1-5])_ma$"), r"current_\1_a", "divide by 1000"),
    (re.compile(r"^force_(\w+)_([xyz])_kn$"), r"force_\1_\2_n", "multiply by 1000"),
)


def column_unit_hint(column: str) -> str:
    """Why an unknown column looks like a schema column in the wrong unit, or ''."""
    low = column.lower()
    for pat, repl, how in _UNIT_MISTAKES:
        if pat.match(low):
            good = re.sub(r"_r([1-5])_", r"_R\1_", pat.sub(repl, low))
            return f"unit mismatch: the schema has {good!r} in SI units ({how}; an import mapping can do it)"
    if low in {c.lower() for c in trialio.COLUMNS} and column not in trialio.COLUMNS:
        good = next(c for c in trialio.COLUMNS if c.lower() == low)
        return f"spelled {column!r}; the schema column is {good!r} (names are case-sensitive)"
    return ""


def check_columns(file: str, columns: dict[str, np.ndarray], sample_rate_hz: float | None = None) -> list[Problem]:
    """Every problem of one trial's columns (names, values, time, ranges); no manifest needed."""
    problems = []
    for c in trialio.REQUIRED:
        if c not in columns:
            similar = [k for k in columns if column_unit_hint(k) and column_unit_hint(k).split("'")[1] == c]
            extra = f" (found {similar[0]!r}: {column_unit_hint(similar[0])})" if similar else ""
            problems.append(Problem(file, f"missing required channel{extra}", c))
    for c in columns:
        if c not in trialio.COLUMNS:
            hint = column_unit_hint(c)
            problems.append(Problem(file, hint or "unknown channel; the schema's columns are listed in "
                                                  "datasets/README.md", c))
    lengths = {c: np.asarray(v).shape for c, v in columns.items()}
    if len(set(lengths.values())) > 1:
        problems.append(Problem(file, f"columns have different lengths {sorted(set(lengths.values()))}"))
        return problems
    n = next(iter(lengths.values()), (0,))[0] if lengths else 0
    if n < MIN_ROWS:
        problems.append(Problem(file, f"only {n} row(s); a trial needs at least {MIN_ROWS} samples"))
        if n == 0:
            return problems
    finite = {}
    for c, v in columns.items():
        v = np.asarray(v, dtype=float)
        bad = ~np.isfinite(v)
        finite[c] = ~bad
        if bad.any():
            kinds = "NaN" if np.isnan(v[bad]).all() else ("inf" if np.isinf(v[bad]).all() else "NaN/inf")
            problems.append(_rows_problem(file, c, bad, f"{int(bad.sum())} non-finite value(s) ({kinds}); "
                                                        f"drop or interpolate these samples before importing"))
    if trialio.TIME in columns:
        problems += _check_time(file, np.asarray(columns[trialio.TIME], dtype=float), sample_rate_hz)
    ranges = channel_ranges()
    for c, v in columns.items():
        if c not in ranges:
            continue
        lo, hi, why = ranges[c]
        v = np.asarray(v, dtype=float)
        out = finite[c] & ((v < lo) | (v > hi))
        if out.any():
            vals = v[out]
            worst = vals[np.argmax(np.abs(vals))]
            msg = f"{int(out.sum())} value(s) outside [{lo:.4g}, {hi:.4g}] ({why}); worst {worst:.4g}"
            msg += _range_unit_hint(c, np.abs(v[finite[c]]).max() if finite[c].any() else 0.0, lo, hi)
            problems.append(_rows_problem(file, c, out, msg))
    return problems


def _range_unit_hint(column: str, vmax: float, lo: float, hi: float) -> str:
    top = max(abs(lo), abs(hi))
    if column.endswith("_rad") and vmax > top and vmax <= 200.0:
        return " -- looks like degrees: the schema wants radians (multiply by pi/180)"
    if column.endswith("_m") and vmax > 1.0:
        return " -- looks like millimetres: the schema wants metres (divide by 1000)"
    if column.endswith("_nm") and vmax > 1000.0:
        return " -- looks like N*mm: the schema wants N*m (divide by 1000)"
    return ""


def _check_time(file: str, t: np.ndarray, fs: float | None) -> list[Problem]:
    problems = []
    ok = np.isfinite(t)
    if ok.sum() < 2:
        return problems
    tt = t[ok]
    rows = np.flatnonzero(ok)
    dt = np.diff(tt)
    dup = dt == 0
    back = dt < 0
    if dup.any():
        m = np.zeros(t.size, bool)
        m[rows[1:][dup]] = True
        problems.append(_rows_problem(file, trialio.TIME, m, f"{int(dup.sum())} duplicated time stamp(s) "
                                                             f"(time must increase strictly)"))
    if back.any():
        m = np.zeros(t.size, bool)
        m[rows[1:][back]] = True
        problems.append(_rows_problem(file, trialio.TIME, m, f"time goes backwards {int(back.sum())} time(s) "
                                                             f"(not monotonic: sort the rows or split the trial)"))
    pos = dt[dt > 0]
    if pos.size == 0 or fs is None:
        return problems
    median = float(np.median(pos))
    expected = 1.0 / fs
    if abs(median - expected) > RATE_TOLERANCE * expected:
        hint = ""
        if abs(median / 1000.0 - expected) <= RATE_TOLERANCE * expected:
            hint = " -- the time column looks like milliseconds: the schema wants seconds (divide by 1000)"
        problems.append(Problem(file, f"sample rate {1 / median:.6g} Hz (median spacing {median:.6g} s) "
                                      f"disagrees with the manifest's sample_rate_hz = {fs:g}{hint}",
                                trialio.TIME))
        return problems
    gap = dt > GAP_SAMPLES * expected
    if gap.any():
        m = np.zeros(t.size, bool)
        m[rows[1:][gap]] = True
        longest = float(dt[gap].max())
        problems.append(_rows_problem(file, trialio.TIME, m, f"{int(gap.sum())} gap(s) in time (dropped samples; "
                                                             f"longest {longest:.4g} s = {longest * fs:.1f} "
                                                             f"sample periods): resample or split the trial"))
    return problems


# File metadata that must agree with the manifest: (meta key, manifest source, field).
def _compare_meta(file: str, meta: dict, trial: TrialInfo, part: ParticipantInfo | None) -> list[Problem]:
    problems = []
    if not isinstance(meta, dict):
        return [Problem(file, f"the trial metadata is a {type(meta).__name__}, expected a JSON object")]
    fmt = meta.get("format")
    if meta and fmt is not None and fmt != trialio.FORMAT:
        problems.append(Problem(file, f"metadata format {fmt!r} is not {trialio.FORMAT!r}"))
    expect = {"experiment": trial.experiment, "plane_deg": trial.plane_deg, "elbow_deg": trial.elbow_deg,
              "locked": list(trial.locked), "strapped": list(trial.strapped),
              "sample_rate_hz": trial.sample_rate_hz, "participant": trial.participant, "trial": trial.id}
    if part is not None:
        expect["side"] = part.side
    for key, want in expect.items():
        if key not in meta:
            continue
        got = meta[key]
        if isinstance(want, float):
            same = isinstance(got, (int, float)) and not isinstance(got, bool) and math.isclose(
                got, want, rel_tol=1e-6, abs_tol=1e-9)
        elif isinstance(want, list):
            same = isinstance(got, list) and sorted(map(str, got)) == sorted(want)
        else:
            same = got == want
        if not same:
            problems.append(Problem(file, f"file metadata says {key} = {got!r}, the manifest says {want!r}; "
                                          f"fix whichever is wrong", key))
    return problems


def _check_files(root: Path, manifest: Manifest) -> list[Problem]:
    problems = []
    parts = {p.id: p for p in manifest.participants}
    listed = set()
    for t in manifest.trials:
        path = root / t.file
        listed.add(path.resolve())
        file = str(path)
        try:
            cols, meta = trialio.read_trial(path)
        except trialio.TrialFileError as e:
            problems.append(Problem(file, f"cannot be read as a trial: {str(e).removeprefix(file + ': ')}"))
            continue
        except Exception as e:  # noqa: BLE001 -- an untrusted file must not crash validation
            problems.append(Problem(file, f"cannot be read as a trial ({type(e).__name__}: {e})"))
            continue
        problems += check_columns(file, cols, t.sample_rate_hz)
        problems += _compare_meta(file, meta, t, parts.get(t.participant))
        for name, st in t.streams.items():
            if missing := [c for c in st.columns if c not in cols]:
                problems.append(Problem(str(root / MANIFEST), f"stream {name!r} lists {missing}, which {file} "
                                                              f"does not have", f"trial {t.id}.streams"))
    for f in sorted(root.rglob("*.parquet")):
        if f.resolve() not in listed and not any(part.startswith(".") for part in f.relative_to(root).parts):
            problems.append(Problem(str(f), "trial file not listed in the manifest: add a trial entry for it "
                                            "or move it out of the dataset"))
    return problems


def write_manifest(root: Path, manifest: Manifest, *, overwrite: bool = False) -> Path:
    """Write ``root/manifest.json`` atomically."""
    from coexos_id.model.params import write_json_atomic
    path = Path(root) / MANIFEST
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    write_json_atomic(path, manifest.to_json())
    return path
