"""``manifest.json``: read and check it into a :class:`~coexos_id.data.schema.Manifest`, and write it.

Every problem of the manifest itself (fields, units, ranges, ids, references between participants and
trials) is collected, not just the first, as :class:`~coexos_id.data.problems.DatasetProblem` s naming the
file and the field (``participant P01.height_m``).
"""

from __future__ import annotations

import functools
import json
import math
import re
import types
from pathlib import Path
from typing import Any

from coexos_id import fileio
from coexos_id.data import trialio
from coexos_id.data.problems import DatasetError, DatasetProblem
from coexos_id.data.schema import (
    DESIGNED,
    EXPERIMENTS,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    PARTICIPANT_OPTIONAL,
    PARTICIPANT_REQUIRED,
    PROTOCOL_FIELDS,
    STREAM_FIELDS,
    TRIAL_OPTIONAL,
    TRIAL_REQUIRED,
    Manifest,
    ParticipantInfo,
    StreamInfo,
    TrialInfo,
)
from coexos_id.model import names

MAX_SAMPLE_RATE_HZ = 10_000.0
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")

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


def read_manifest(root: Path) -> tuple[Manifest | None, list[DatasetProblem]]:
    """Parse ``root/manifest.json`` -> (manifest or None, problems of the manifest itself)."""
    path = root / MANIFEST
    where = str(path)
    if not root.is_dir():
        return None, [DatasetProblem(str(root), "no such dataset directory")]
    if not path.is_file():
        hint = ""
        if (root / "dataset" / MANIFEST).is_file():
            hint = f"; did you mean {root / 'dataset'}? (simulate-cohort writes the dataset there)"
        return None, [DatasetProblem(where, f"missing: a dataset needs {MANIFEST} (see datasets/README.md){hint}")]
    try:
        doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError, RecursionError) as e:
        return None, [DatasetProblem(where, f"not valid JSON ({e})")]
    except OSError as e:
        return None, [DatasetProblem(where, f"cannot be read ({e.strerror or e})")]
    return parse_document(doc, where)


def parse_document(doc: Any, where: str) -> tuple[Manifest | None, list[DatasetProblem]]:
    """A manifest's JSON document -> (manifest or None, its problems); ``where`` names the file."""
    if not isinstance(doc, dict):
        return None, [DatasetProblem(where, "expected a JSON object with 'participants' and 'trials'")]
    problems = []
    if doc.get("format") != FORMAT:
        problems.append(DatasetProblem(where, f"'format' is {doc.get('format')!r}, expected {FORMAT!r}", "format"))
    if doc.get("version") != FORMAT_VERSION:
        problems.append(DatasetProblem(where, f"'version' is {doc.get('version')!r}; this coexos-id reads version "
                                       f"{FORMAT_VERSION}", "version"))
    extra = sorted(set(doc) - {"format", "version", "name", "description", "participants", "trials"})
    if extra:
        problems.append(DatasetProblem(where, f"unknown top-level field(s) {extra}"))
    parts, trials = doc.get("participants"), doc.get("trials")
    if not isinstance(parts, list):
        problems.append(DatasetProblem(where, "'participants' must be a list of objects", "participants"))
        parts = []
    if not isinstance(trials, list):
        problems.append(DatasetProblem(where, "'trials' must be a list of objects", "trials"))
        trials = []
    participants = []
    for k, entry in enumerate(parts):
        p, probs = parse_participant(entry, f"participants[{k}]", where)
        problems += probs
        if p is not None:
            participants.append(p)
    ids = [e.get("id") for e in parts if isinstance(e, dict) and isinstance(e.get("id"), str)]
    for dup in sorted({i for i in ids if ids.count(i) > 1}):
        problems.append(DatasetProblem(where, f"participant id {dup!r} appears {ids.count(dup)} times", "participants"))
    sides = {p.id: p.side for p in participants}
    tlist = []
    for k, entry in enumerate(trials):
        t, probs = parse_trial(entry, f"trials[{k}]", where, sides)
        problems += probs
        if t is not None:
            tlist.append(t)
    tids = [e.get("id") for e in trials if isinstance(e, dict) and isinstance(e.get("id"), str)]
    for dup in sorted({i for i in tids if tids.count(i) > 1}):
        problems.append(DatasetProblem(where, f"trial id {dup!r} appears {tids.count(dup)} times", "trials"))
    files = [e.get("file") for e in trials if isinstance(e, dict) and isinstance(e.get("file"), str)]
    for dup in sorted({f for f in files if files.count(f) > 1}):
        problems.append(DatasetProblem(where, f"file {dup!r} is listed by {files.count(dup)} trials", "trials"))
    name = doc.get("name", "")
    desc = doc.get("description", "")
    return Manifest(tuple(participants), tuple(tlist), name if isinstance(name, str) else "",
                    desc if isinstance(desc, str) else ""), problems


# What validate accepts for a trial's set-up (the writers and the command line check the same).
PLANE_RANGE_DEG = (-30.0, 135.0)          # plane of elevation: R1's range
ELBOW_RANGE_DEG = (30.0, 180.0)           # elbow angle alpha, 180 = extended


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
        problems.append(DatasetProblem(where, f"{key} = {v!r} is not a finite number", f"{loc}.{key}"))
        return None
    if not lo <= v <= hi:
        problems.append(DatasetProblem(where, f"{key} = {v:g} is outside {lo:g}-{hi:g} ({what})", f"{loc}.{key}"))
        return None
    return float(v)


def parse_participant(entry: Any, loc: str, where: str) -> tuple[ParticipantInfo | None, list[DatasetProblem]]:
    if not isinstance(entry, dict):
        return None, [DatasetProblem(where, "expected an object", loc)]
    problems: list[DatasetProblem] = []
    pid = entry.get("id")
    if isinstance(pid, str) and _ID.match(pid):
        loc = f"participant {pid}"
    else:
        problems.append(DatasetProblem(where, f"id {pid!r}: give a short name of letters, digits, '_', '-', '.'",
                                f"{loc}.id"))
    known = PARTICIPANT_REQUIRED + tuple(PARTICIPANT_OPTIONAL)
    for key in sorted(set(entry) - set(known)):
        problems.append(DatasetProblem(where, f"unknown field {key!r}{_unit_hint(key, known)}", loc))
    for key in PARTICIPANT_REQUIRED:
        if key not in entry:
            problems.append(DatasetProblem(where, f"missing field {key!r}", loc))
    side, sex = entry.get("side"), entry.get("sex")
    if "side" in entry and side not in names.SIDES:
        problems.append(DatasetProblem(where, f"side {side!r} must be one of {names.SIDES}", f"{loc}.side"))
    if "sex" in entry and sex not in names.SEXES:
        problems.append(DatasetProblem(where, f"sex {sex!r} must be one of {names.SEXES} (selects de Leva's table)",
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
    return {n: (spec.lo, spec.hi) for n, spec in params.spec_table().items()}


def parse_trial(entry: Any, loc: str, where: str,
                sides: dict[str, str]) -> tuple[TrialInfo | None, list[DatasetProblem]]:
    if not isinstance(entry, dict):
        return None, [DatasetProblem(where, "expected an object", loc)]
    problems: list[DatasetProblem] = []
    tid = entry.get("id")
    if isinstance(tid, str) and _ID.match(tid):
        loc = f"trial {tid}"
    else:
        problems.append(DatasetProblem(where, f"id {tid!r}: give a short name of letters, digits, '_', '-', '.'",
                                f"{loc}.id"))
    known = TRIAL_REQUIRED + TRIAL_OPTIONAL
    for key in sorted(set(entry) - set(known)):
        problems.append(DatasetProblem(where, f"unknown field {key!r}{_unit_hint(key, known)}", loc))
    for key in TRIAL_REQUIRED:
        if key not in entry:
            problems.append(DatasetProblem(where, f"missing field {key!r}", loc))
    pid = entry.get("participant")
    if "participant" in entry and pid not in sides:
        problems.append(DatasetProblem(where, f"unknown participant {pid!r}; add it to 'participants' "
                                       f"(known: {sorted(sides)})", f"{loc}.participant"))
    exp = entry.get("experiment")
    if "experiment" in entry and exp not in EXPERIMENTS:
        problems.append(DatasetProblem(where, f"experiment {exp!r} must be one of {EXPERIMENTS}", f"{loc}.experiment"))
    vals = {}
    if "plane_deg" in entry:
        vals["plane_deg"] = _number(entry, "plane_deg", loc, where, problems, *PLANE_RANGE_DEG,
                                    "plane of elevation, degrees (R1 range)")
    if "elbow_deg" in entry:
        vals["elbow_deg"] = _number(entry, "elbow_deg", loc, where, problems, *ELBOW_RANGE_DEG,
                                    "elbow angle alpha, degrees, 180 = extended")
    if "sample_rate_hz" in entry:
        vals["sample_rate_hz"] = _number(entry, "sample_rate_hz", loc, where, problems, 1e-3, MAX_SAMPLE_RATE_HZ,
                                         "Hz")
    for key, allowed in (("locked", names.PASSIVE_JOINTS), ("strapped", names.CUFFS)):
        v = entry.get(key)
        if key not in entry:
            continue
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            problems.append(DatasetProblem(where, f"{key} must be a list of names from {allowed}", f"{loc}.{key}"))
        elif bad := [x for x in v if x not in allowed] or [x for x in set(v) if v.count(x) > 1]:
            problems.append(DatasetProblem(where, f"{key}: {bad} not allowed (names from {allowed}, each once)",
                                    f"{loc}.{key}"))
        else:
            vals[key] = tuple(x for x in allowed if x in v)
    f = entry.get("file")
    if "file" in entry:
        if not isinstance(f, str) or not f.endswith(".parquet"):
            problems.append(DatasetProblem(where, f"file {f!r}: give the trial file's path relative to the dataset, "
                                           f"ending in .parquet", f"{loc}.file"))
        elif Path(f).is_absolute() or ".." in Path(f).parts or "\\" in f:
            problems.append(DatasetProblem(where, f"file {f!r} must be a relative path inside the dataset "
                                           f"(forward slashes, no '..')", f"{loc}.file"))
    proto = entry.get("protocol", {})
    if not isinstance(proto, dict) or set(proto) - set(PROTOCOL_FIELDS) or not all(
            is_number(v) for v in proto.values()):
        problems.append(DatasetProblem(where, f"protocol must be an object of numbers with keys from {PROTOCOL_FIELDS}",
                                f"{loc}.protocol"))
        proto = {}
    elif proto and exp == DESIGNED:
        problems.append(DatasetProblem(where, f"protocol (the paper's timing, {PROTOCOL_FIELDS}) applies to "
                                       f"experiments I-IV; a {DESIGNED} trial's moves are in its session file",
                                       f"{loc}.protocol"))
    streams, probs = _streams(entry.get("streams", {}), f"{loc}.streams", where)
    problems += probs
    notes = entry.get("notes", "")
    if not isinstance(notes, str):
        problems.append(DatasetProblem(where, "notes must be a string", f"{loc}.notes"))
    if problems:
        return None, problems
    info = TrialInfo(id=tid, participant=pid, experiment=exp, file=f,
                     protocol=types.MappingProxyType(dict(proto)),
                     streams=types.MappingProxyType(streams), notes=notes, **vals)
    try:
        info.spec()
    except (ValueError, TypeError) as e:
        return None, [DatasetProblem(where, f"not a valid trial: {e}", loc)]
    return info, []


def _streams(doc: Any, loc: str, where: str) -> tuple[dict[str, StreamInfo], list[DatasetProblem]]:
    if not isinstance(doc, dict):
        return {}, [DatasetProblem(where, "streams must be an object {stream name: {columns, delay_s, ...}}", loc)]
    out, problems, seen = {}, [], {}
    for name, st in doc.items():
        sloc = f"{loc}.{name}"
        if not isinstance(st, dict):
            problems.append(DatasetProblem(where, "expected an object with 'columns'", sloc))
            continue
        if extra := sorted(set(st) - set(STREAM_FIELDS)):
            problems.append(DatasetProblem(where, f"unknown field(s) {extra}; known: {STREAM_FIELDS}", sloc))
        cols = st.get("columns")
        if not isinstance(cols, list) or not cols or not all(isinstance(c, str) for c in cols):
            problems.append(DatasetProblem(where, "columns must be a non-empty list of schema column names", sloc))
            continue
        if bad := [c for c in cols if c not in trialio.COLUMNS or c == trialio.TIME]:
            problems.append(DatasetProblem(where, f"{bad} are not data columns of the schema", sloc))
        for c in cols:
            if c in seen:
                problems.append(DatasetProblem(where, f"column {c} is in streams {seen[c]!r} and {name!r}; "
                                               f"a column has one clock", sloc))
            seen[c] = name
        delay = st.get("delay_s")
        if delay is not None and (not is_number(delay) or abs(delay) > 10.0):
            problems.append(DatasetProblem(where, f"delay_s = {delay!r} must be a number of seconds (|delay| <= 10)",
                                           sloc))
            continue
        method, reliable = st.get("method", ""), st.get("reliable", False)
        if not isinstance(method, str) or not isinstance(reliable, bool):
            problems.append(DatasetProblem(where, "method must be a string and reliable true/false", sloc))
            continue
        out[name] = StreamInfo(tuple(cols), None if delay is None else float(delay), method, reliable)
    return out, problems


def write_manifest(root: Path, manifest: Manifest, *, overwrite: bool = False) -> Path:
    """Write ``root/manifest.json`` atomically."""
    path = Path(root) / MANIFEST
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    check_before_write(manifest, path)
    fileio.write_json_atomic(path, manifest.to_json())
    return path


def check_before_write(manifest: Manifest, path: Path) -> None:
    """Refuse (:class:`DatasetError`) a manifest that ``validate`` would reject, before anything is written."""
    doc = manifest.to_json()
    bad = fileio.non_finite_fields(doc)
    problems = [DatasetProblem(str(path), "NaN or infinity: give a finite number", f) for f in bad]
    if not problems:
        problems = parse_document(doc, str(path))[1]
    if problems:
        raise DatasetError(problems, Path(path).parent)
