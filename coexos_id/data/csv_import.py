"""Importing a lab system's CSV export into a dataset, through a documented column mapping.

A mapping file (TOML, ``datasets/examples/lab_mapping.toml``; the full
description is in ``datasets/README.md``, "Importing CSV") says which source
column becomes which schema column, in which unit, through which acquisition
stream::

    format = "coexos-id/csv-mapping"
    version = 1
    [csv]
    delimiter = ","
    skip_rows = 2                       # banner lines above the header
    [time]
    column = "Time [ms]"
    unit = "ms"
    [columns]
    "Enc R2 [deg]" = { to = "angle_R2_rad", unit = "deg" }                  # stream "encoder" (default)
    "T2 [Nm]"      = { to = "torque_R2_nm", unit = "N*m", stream = "torque" }
    "DW3 [mm]"     = { to = "d3_m", unit = "mm", stream = "daq" }
    "DAQ R2 [deg]" = { sync = "angle_R2_rad", unit = "deg", stream = "daq" }  # copy of R2 on the DAQ's clock
    [fill]
    d1_m = 0.0                          # not recorded (P1 locked): a constant

``value_SI = raw * factor(unit) * scale + offset`` (``scale`` default 1,
``offset`` default 0, in SI).  The stream that holds the angles is the clock;
the delay of every other stream is estimated (``datasets_align``): from its
sync column if it has one (reliable), else from the motion (indicative only).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import types
from pathlib import Path

import numpy as np

from coexos_id.data import align as datasets_align
from coexos_id.data import datasets, trialio

MAPPING_FORMAT = "coexos-id/csv-mapping"
MAPPING_VERSION = 1

# unit -> (dimension, factor to SI).  Spellings people use for the same unit are listed once each.
UNITS: dict[str, tuple[str, float]] = {
    "rad": ("angle", 1.0), "mrad": ("angle", 1e-3), "deg": ("angle", math.pi / 180.0),
    "m": ("length", 1.0), "cm": ("length", 1e-2), "mm": ("length", 1e-3), "um": ("length", 1e-6),
    "s": ("time", 1.0), "ms": ("time", 1e-3), "us": ("time", 1e-6),
    "N*m": ("torque", 1.0), "Nm": ("torque", 1.0), "N*mm": ("torque", 1e-3), "Nmm": ("torque", 1e-3),
    "mN*m": ("torque", 1e-3),
    "A": ("current", 1.0), "mA": ("current", 1e-3),
    "N": ("force", 1.0), "kN": ("force", 1e3),
}
_SUFFIX_DIMENSION = (("_rad", "angle"), ("_nm", "torque"), ("_m", "length"), ("_s", "time"), ("_a", "current"),
                     ("_n", "force"))
ENTRY_KEYS = ("to", "sync", "unit", "scale", "offset", "stream")
DEFAULT_STREAM = "encoder"


class MappingError(trialio.TrialFileError):
    """A mapping file that cannot be used; the message lists every problem."""


def dimension_of(column: str) -> str:
    for suffix, dim in _SUFFIX_DIMENSION:
        if column.endswith(suffix):
            return dim
    raise KeyError(column)


@dataclasses.dataclass(frozen=True)
class ColumnMap:
    source: str
    target: str                # schema column (or, for a sync column, the reference column it copies)
    factor: float              # unit factor * scale
    offset: float
    stream: str
    is_sync: bool = False


@dataclasses.dataclass(frozen=True)
class Mapping:
    path: str
    delimiter: str
    skip_rows: int
    time: ColumnMap
    columns: tuple[ColumnMap, ...]
    fill: types.MappingProxyType

    @property
    def reference_stream(self) -> str:
        return next(c.stream for c in self.columns if c.target.startswith("angle_") and not c.is_sync)


def read_mapping(path: str | os.PathLike) -> Mapping:
    """Parse and check a mapping file; raises :class:`MappingError` listing every problem."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MappingError(f"{path}: no such mapping file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise MappingError(f"{path}: not valid TOML ({e})") from None
    problems: list[str] = []
    if doc.get("format") != MAPPING_FORMAT or doc.get("version") != MAPPING_VERSION:
        problems.append(f'expected format = "{MAPPING_FORMAT}" and version = {MAPPING_VERSION}')
    if extra := sorted(set(doc) - {"format", "version", "csv", "time", "columns", "fill"}):
        problems.append(f"unknown table(s) {extra}")
    csv = doc.get("csv", {})
    delimiter = csv.get("delimiter", ",") if isinstance(csv, dict) else ","
    skip = csv.get("skip_rows", 0) if isinstance(csv, dict) else 0
    if not isinstance(csv, dict) or set(csv) - {"delimiter", "skip_rows"}:
        problems.append("[csv] takes delimiter and skip_rows only")
    if not isinstance(delimiter, str) or len(delimiter) != 1:
        problems.append(f"[csv] delimiter {delimiter!r} must be one character")
        delimiter = ","
    if isinstance(skip, bool) or not isinstance(skip, int) or skip < 0:
        problems.append(f"[csv] skip_rows {skip!r} must be a whole number >= 0")
        skip = 0

    def entry(source: str, e, loc: str, is_time: bool = False) -> ColumnMap | None:
        if not isinstance(e, dict):
            problems.append(f"{loc}: expected a table like {{ to = \"d3_m\", unit = \"mm\" }}")
            return None
        keys = ("column", "unit", "scale", "offset") if is_time else ENTRY_KEYS
        if extra := sorted(set(e) - set(keys)):
            problems.append(f"{loc}: unknown key(s) {extra}; known: {keys}")
        if is_time:
            target, sync = trialio.TIME, False
        else:
            if ("to" in e) == ("sync" in e):
                problems.append(f"{loc}: give exactly one of 'to' (a schema column) or 'sync' "
                                f"(the schema column this column copies)")
                return None
            target, sync = e.get("to", e.get("sync")), "sync" in e
            if not isinstance(target, str) or target not in trialio.COLUMNS or target == trialio.TIME:
                hint = datasets.column_unit_hint(str(target))
                problems.append(f"{loc}: {target!r} is not a data column of the schema"
                                + (f" ({hint})" if hint else "; see datasets/README.md"))
                return None
        unit = e.get("unit")
        want = dimension_of(target)
        if unit is None:
            factor = 1.0
        elif not isinstance(unit, str) or unit not in UNITS:
            problems.append(f"{loc}: unknown unit {unit!r}; known: {sorted(UNITS)} (or use scale)")
            return None
        elif UNITS[unit][0] != want:
            problems.append(f"{loc}: unit {unit!r} is a unit of {UNITS[unit][0]}; {target} needs one of {want}")
            return None
        else:
            factor = UNITS[unit][1]
        scale, offset = e.get("scale", 1.0), e.get("offset", 0.0)
        for k, v in (("scale", scale), ("offset", offset)):
            if not datasets.is_number(v):
                problems.append(f"{loc}: {k} = {v!r} must be a finite number")
                return None
        if scale == 0:
            problems.append(f"{loc}: scale = 0 would erase the channel")
            return None
        stream = e.get("stream", DEFAULT_STREAM)
        if not isinstance(stream, str) or not re.match(r"^[a-z][a-z0-9_]{0,31}$", stream):
            problems.append(f"{loc}: stream {stream!r} must be a short lower-case name")
            return None
        return ColumnMap(source, target, factor * scale, float(offset), stream, sync)

    t = doc.get("time")
    time_map = None
    if not isinstance(t, dict) or not isinstance(t.get("column"), str):
        problems.append('[time] needs column = "<the CSV\'s time column>" (and its unit)')
    else:
        time_map = entry(t["column"], t, "[time]", is_time=True)
    cols = doc.get("columns", {})
    maps: list[ColumnMap] = []
    if not isinstance(cols, dict) or not cols:
        problems.append("[columns] must map source column names to schema columns")
        cols = {}
    for src, e in cols.items():
        m = entry(src, e, f"[columns] {src!r}")
        if m is not None:
            maps.append(m)
    fill = doc.get("fill", {})
    if not isinstance(fill, dict):
        problems.append("[fill] must map schema columns to constants")
        fill = {}
    for c, v in fill.items():
        if c not in trialio.COLUMNS or c == trialio.TIME:
            problems.append(f"[fill] {c!r} is not a data column of the schema")
        elif not datasets.is_number(v):
            problems.append(f"[fill] {c} = {v!r} must be a finite number (SI)")
    targets = [m.target for m in maps if not m.is_sync] + list(fill)
    for dup in sorted({c for c in targets if targets.count(c) > 1}):
        problems.append(f"{dup} is produced {targets.count(dup)} times (columns and fill together)")
    angle_streams = {m.stream for m in maps if m.target.startswith("angle_") and not m.is_sync}
    if len(angle_streams) > 1:
        problems.append(f"the angle columns come from several streams {sorted(angle_streams)}; the encoders "
                        f"are the clock, so they must share one")
    if not angle_streams and maps:
        problems.append("no angle column is mapped: the encoder angles are required and define the clock")
    for m in maps:
        if m.is_sync:
            ref = next((x for x in maps if x.target == m.target and not x.is_sync), None)
            if ref is None:
                problems.append(f"[columns] {m.source!r}: sync copies {m.target}, which no column provides")
            elif ref.stream == m.stream:
                problems.append(f"[columns] {m.source!r}: a sync column must be in another stream than "
                                f"{m.target} (both are in {m.stream!r})")
    syncs = [m.stream for m in maps if m.is_sync]
    for dup in sorted({s for s in syncs if syncs.count(s) > 1}):
        problems.append(f"stream {dup!r} has {syncs.count(dup)} sync columns; give one")
    if problems:
        raise MappingError(f"{path}: " + "; ".join(problems))
    return Mapping(str(path), delimiter, skip, time_map, tuple(maps),
                   types.MappingProxyType({c: float(v) for c, v in fill.items()}))


@dataclasses.dataclass(frozen=True)
class Imported:
    """A converted trial: schema columns, streams with their delay estimates, and the rows trimmed."""
    columns: dict[str, np.ndarray]
    streams: dict[str, datasets.StreamInfo]
    estimates: dict[str, datasets_align.DelayEstimate]
    applied: dict[str, bool]
    sample_rate_hz: float
    trimmed_rows: tuple[int, int]
    problems: list[datasets.Problem]


def read_csv(path: str | os.PathLike, mapping: Mapping) -> dict[str, np.ndarray]:
    """The mapped source columns of a CSV file as float64 arrays (raw units)."""
    import pyarrow as pa
    import pyarrow.csv as pcsv
    path = Path(path)
    wanted = [mapping.time.source] + [m.source for m in mapping.columns]
    try:
        head = pcsv.read_csv(path, read_options=pcsv.ReadOptions(skip_rows=mapping.skip_rows, block_size=1 << 16),
                             parse_options=pcsv.ParseOptions(delimiter=mapping.delimiter),
                             convert_options=pcsv.ConvertOptions(include_columns=[], include_missing_columns=False))
        header = head.column_names
    except FileNotFoundError:
        raise trialio.TrialFileError(f"{path}: no such CSV file") from None
    except (pa.ArrowException, OSError) as e:
        raise trialio.TrialFileError(f"{path}: cannot be read as CSV ({e})") from None
    if missing := [c for c in wanted if c not in header]:
        raise trialio.TrialFileError(f"{path}: column(s) {missing} named in {mapping.path} are not in the CSV "
                                     f"header (found {header}); check [csv] skip_rows and delimiter")
    try:
        table = pcsv.read_csv(path, read_options=pcsv.ReadOptions(skip_rows=mapping.skip_rows),
                              parse_options=pcsv.ParseOptions(delimiter=mapping.delimiter),
                              convert_options=pcsv.ConvertOptions(
                                  include_columns=wanted, column_types={c: pa.float64() for c in wanted}))
    except (pa.ArrowException, OSError) as e:
        line_hint = f" (CSV line = data row + {mapping.skip_rows + 2})"
        raise trialio.TrialFileError(f"{path}: {e}{line_hint}") from None
    return {c: table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in wanted}


def convert(raw: dict[str, np.ndarray], mapping: Mapping, *, sample_rate_hz: float | None = None,
            align: bool = False, source: str = "csv") -> Imported:
    """Raw CSV columns -> schema columns, stream delay estimates (applied if ``align`` and reliable)."""
    t = raw[mapping.time.source] * mapping.time.factor + mapping.time.offset
    cols = {trialio.TIME: t}
    sync = {}
    for m in mapping.columns:
        v = raw[m.source] * m.factor + m.offset
        if m.is_sync:
            sync[m.stream] = (m.target, v)
        else:
            cols[m.target] = v
    for c, v in mapping.fill.items():
        cols[c] = np.full(t.shape, v)
    fs = sample_rate_hz or _nominal_rate(t)
    problems = datasets.check_columns(source, cols, fs)
    streams_cols: dict[str, list[str]] = {}
    for m in mapping.columns:
        if not m.is_sync:
            streams_cols.setdefault(m.stream, []).append(m.target)
    ref_stream = mapping.reference_stream
    estimates, applied = {}, {}
    if not problems:
        angles = np.stack([cols[c] for c in trialio.ANGLES], axis=1)
        motion = datasets_align.motion_channel(angles)
        for s, names_ in streams_cols.items():
            if s == ref_stream:
                continue
            if s in sync:
                target, copy = sync[s]
                estimates[s] = datasets_align.estimate_delay_pair(t, cols[target], copy)
            else:
                estimates[s] = datasets_align.estimate_delay_motion(
                    t, angles[:, motion], np.stack([cols[c] for c in names_], axis=1))
    trim = (0, 0)
    if align and estimates:
        lead = lag = 0
        for s, e in estimates.items():
            applied[s] = e.reliable
            if e.reliable:
                for c in streams_cols[s]:
                    cols[c] = datasets_align.shift_stream(t, cols[c], e.delay_s)
                n = int(math.ceil(abs(e.delay_s) * fs)) + 1
                lag, lead = (max(lag, n), lead) if e.delay_s > 0 else (lag, max(lead, n))
        if lead or lag:
            sl = slice(lead, t.size - lag)
            cols = {c: v[sl] for c, v in cols.items()}
            trim = (lead, lag)
    streams = {}
    for s, names_ in streams_cols.items():
        e = estimates.get(s)
        if e is None:
            streams[s] = datasets.StreamInfo(tuple(names_))
        elif e.reliable:                 # only reliable estimates reach the manifest; all are in the file meta
            left = 0.0 if applied.get(s) else e.delay_s
            streams[s] = datasets.StreamInfo(tuple(names_), round(left, 6), e.method, True)
        else:
            streams[s] = datasets.StreamInfo(tuple(names_))
    return Imported(cols, streams, estimates, applied, float(fs), trim, problems)


def _nominal_rate(t: np.ndarray) -> float:
    dt = np.diff(t[np.isfinite(t)])
    dt = dt[dt > 0]
    if dt.size == 0:
        return 1.0
    fs = 1.0 / float(np.median(dt))
    return float(f"{fs:.6g}")


@dataclasses.dataclass(frozen=True)
class ImportRequest:
    """Where and as what to store an imported trial."""
    dataset: Path
    trial_id: str
    participant: str
    spec: object                    # protocol.TrialSpec
    new_participant: datasets.ParticipantInfo | None = None
    sample_rate_hz: float | None = None
    align: bool = False
    overwrite: bool = False


def import_csv(csv_path: str | os.PathLike, mapping_path: str | os.PathLike, req: ImportRequest):
    """Convert a CSV export and add it to a dataset (trial file + manifest entry).

    Returns ``(TrialInfo, Imported)``.  Raises :class:`datasets.DatasetError`
    listing every problem of the converted data (nothing is written then).
    """
    csv_path = Path(csv_path)
    mapping = read_mapping(mapping_path)
    root = Path(req.dataset)
    if (root / datasets.MANIFEST).exists():
        manifest = datasets.load(root, validate_files=False).manifest
    else:
        manifest = datasets.Manifest((), (), name=root.name)
    parts = {p.id: p for p in manifest.participants}
    if req.participant not in parts:
        if req.new_participant is None:
            raise datasets.DatasetError([datasets.Problem(
                str(root / datasets.MANIFEST), f"unknown participant {req.participant!r}: add it to the manifest, "
                                               f"or give --side, --sex, --height, --weight and --l0 to create it")],
                root)
        parts[req.participant] = req.new_participant
    elif req.new_participant is not None and req.new_participant != parts[req.participant]:
        raise datasets.DatasetError([datasets.Problem(
            str(root / datasets.MANIFEST), f"participant {req.participant!r} exists with other values; "
                                           f"leave out the participant options to use it as it is")], root)
    existing = {t.id: t for t in manifest.trials}
    if req.trial_id in existing and not req.overwrite:
        raise FileExistsError(f"trial {req.trial_id!r} is already in {root / datasets.MANIFEST}; "
                              f"pass --overwrite to replace it")
    imp = convert(read_csv(csv_path, mapping), mapping, sample_rate_hz=req.sample_rate_hz, align=req.align,
                  source=str(csv_path))
    if imp.problems:
        raise datasets.DatasetError(imp.problems, csv_path)
    spec = req.spec
    rel = f"trials/{req.trial_id}.parquet"
    info = datasets.TrialInfo(id=req.trial_id, participant=req.participant, experiment=spec.experiment,
                              plane_deg=float(spec.plane_deg), elbow_deg=float(spec.elbow_deg),
                              locked=tuple(spec.locked), strapped=tuple(spec.strapped),
                              sample_rate_hz=imp.sample_rate_hz, file=rel,
                              streams=types.MappingProxyType(imp.streams))
    meta = {"trial": info.id, "participant": info.participant, "experiment": info.experiment,
            "plane_deg": info.plane_deg, "elbow_deg": info.elbow_deg, "locked": list(info.locked),
            "strapped": list(info.strapped), "sample_rate_hz": info.sample_rate_hz,
            "side": parts[req.participant].side, "source": f"coexos-id import-csv {csv_path.name}",
            "mapping": Path(mapping.path).name,
            "time_alignment": {s: {**e.as_json(), "applied": imp.applied.get(s, False)}
                               for s, e in imp.estimates.items()},
            "trimmed_rows": list(imp.trimmed_rows)}
    trialio.write_trial(root / rel, imp.columns, meta, overwrite=req.overwrite)
    trials = tuple(info if t.id == info.id else t for t in manifest.trials) if info.id in existing \
        else manifest.trials + (info,)
    new = dataclasses.replace(manifest, participants=tuple(parts.values()), trials=trials)
    datasets.write_manifest(root, new, overwrite=True)
    return info, imp
