"""The mapping file of a CSV import: which source column becomes which schema column, in which unit.

A mapping file (TOML, ``datasets/examples/lab_mapping.toml``; the full description is in
``datasets/README.md``, "Importing CSV") says which source column becomes which schema column, in
which unit, through which acquisition stream::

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

``value_SI = raw * factor(unit) * scale + offset`` (``scale`` default 1, ``offset`` default 0, in SI).
The tables are read through :func:`coexos_id.fileio.read_toml` and checked by
:func:`coexos_id.fileio.check_table` against the dataclasses below; what depends on several keys
(a unit's dimension, the streams' clocks, sync columns) is checked here.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import types
from pathlib import Path

from coexos_id import fileio
from coexos_id.data import trialio
from coexos_id.data.manifest import is_number
from coexos_id.data.validate import column_unit_hint

MAPPING_FORMAT = "coexos-id/csv-mapping"
MAPPING_VERSION = 1
TABLES = ("format", "version", "csv", "time", "columns", "fill")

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
DEFAULT_STREAM = "encoder"
_STREAM_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


class MappingError(trialio.TrialFileError):
    """A mapping file that cannot be used; the message lists every problem."""


def dimension_of(column: str) -> str:
    for suffix, dim in _SUFFIX_DIMENSION:
        if column.endswith(suffix):
            return dim
    raise KeyError(column)


# ---------------------------------------------------------------------------
# The tables' keys and types (fileio.check_table)

def _one_char(raw):
    if not isinstance(raw, str) or len(raw) != 1:
        raise ValueError(f"{raw!r} must be one character")
    return raw


def _unit(raw):
    if not isinstance(raw, str) or raw not in UNITS:
        raise ValueError(f"unknown unit {raw!r}; known: {sorted(UNITS)} (or use scale)")
    return raw


def _stream(raw):
    if not isinstance(raw, str) or not _STREAM_RE.match(raw):
        raise ValueError(f"stream {raw!r} must be a short lower-case name")
    return raw


@dataclasses.dataclass(frozen=True)
class CsvTable:
    """``[csv]``: how the file is split into columns."""
    delimiter: str = dataclasses.field(default=",", metadata={"parse": _one_char})
    skip_rows: int = dataclasses.field(default=0, metadata={"min": 0})


@dataclasses.dataclass(frozen=True)
class TimeEntry:
    """``[time]``: the time column, its unit and an optional linear map to seconds."""
    column: str = ""
    unit: str | None = dataclasses.field(default=None, metadata={"parse": _unit})
    scale: float = 1.0
    offset: float = 0.0


@dataclasses.dataclass(frozen=True)
class ColumnEntry:
    """One entry of ``[columns]``: ``to`` a schema column, or ``sync`` (a copy of one on another clock)."""
    to: str | None = None
    sync: str | None = None
    unit: str | None = dataclasses.field(default=None, metadata={"parse": _unit})
    scale: float = 1.0
    offset: float = 0.0
    stream: str = dataclasses.field(default=DEFAULT_STREAM, metadata={"parse": _stream})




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


# ---------------------------------------------------------------------------
# Reading

def read_mapping(path: str | os.PathLike) -> Mapping:
    """Parse and check a mapping file; raises :class:`MappingError` listing every problem."""
    path = Path(path)
    doc = fileio.read_toml(path, "mapping file", MappingError)
    problems: list[str] = []
    if doc.get("format") != MAPPING_FORMAT or doc.get("version") != MAPPING_VERSION:
        problems.append(f'expected format = "{MAPPING_FORMAT}" and version = {MAPPING_VERSION}')
    if extra := sorted(set(doc) - set(TABLES)):
        problems.append(f"unknown table(s) {extra}")
    csv, probs = fileio.check_table(doc.get("csv", {}), CsvTable, "csv")
    problems += probs
    t = doc.get("time")
    time_map = None
    if not isinstance(t, dict) or not isinstance(t.get("column"), str):
        problems.append('[time] needs column = "<the CSV\'s time column>" (and its unit)')
    else:
        time_map = _entry(t["column"], t, "time", problems, is_time=True)
    maps = _columns(doc.get("columns", {}), problems)
    fill = _fill(doc.get("fill", {}), problems)
    problems += _check_streams(maps, fill)
    if problems:
        raise MappingError(f"{path}: " + "; ".join(problems))
    return Mapping(str(path), csv.get("delimiter", ","), csv.get("skip_rows", 0), time_map, tuple(maps),
                   types.MappingProxyType({c: float(v) for c, v in fill.items()}))


def _columns(cols, problems: list[str]) -> list[ColumnMap]:
    if not isinstance(cols, dict) or not cols:
        problems.append("[columns] must map source column names to schema columns")
        return []
    maps = [_entry(src, e, f"columns {src!r}", problems) for src, e in cols.items()]
    return [m for m in maps if m is not None]


def _fill(fill, problems: list[str]) -> dict:
    if not isinstance(fill, dict):
        problems.append("[fill] must map schema columns to constants")
        return {}
    for c, v in fill.items():
        if c not in trialio.COLUMNS or c == trialio.TIME:
            problems.append(f"[fill] {c!r} is not a data column of the schema")
        elif not is_number(v):
            problems.append(f"[fill] {c} = {v!r} must be a finite number (SI)")
    return fill


def _entry(source: str, e, where: str, problems: list[str], is_time: bool = False) -> ColumnMap | None:
    """One ``[columns]`` entry (or ``[time]``) -> its :class:`ColumnMap`; problems appended, None if unusable."""
    if not isinstance(e, dict):
        problems.append(f"[{where}] expected a table like {{ to = \"d3_m\", unit = \"mm\" }}")
        return None
    kw, probs = fileio.check_table(e, TimeEntry if is_time else ColumnEntry, where)
    problems += probs
    if probs:
        return None
    if is_time:
        target, sync = trialio.TIME, False
    else:
        if ("to" in kw) == ("sync" in kw):
            problems.append(f"[{where}] give exactly one of 'to' (a schema column) or 'sync' "
                            f"(the schema column this column copies)")
            return None
        target, sync = kw.get("to", kw.get("sync")), "sync" in kw
        if target not in trialio.COLUMNS or target == trialio.TIME:
            hint = column_unit_hint(str(target))
            problems.append(f"[{where}] {target!r} is not a data column of the schema"
                            + (f" ({hint})" if hint else "; see datasets/README.md"))
            return None
    unit, want = kw.get("unit"), dimension_of(target)
    if unit is not None and UNITS[unit][0] != want:
        problems.append(f"[{where}] unit {unit!r} is a unit of {UNITS[unit][0]}; {target} needs one of {want}")
        return None
    scale, offset = kw.get("scale", 1.0), kw.get("offset", 0.0)
    if scale == 0:
        problems.append(f"[{where}] scale = 0 would erase the channel")
        return None
    factor = 1.0 if unit is None else UNITS[unit][1]
    return ColumnMap(source, target, factor * scale, float(offset), kw.get("stream", DEFAULT_STREAM), sync)


def _check_streams(maps: list[ColumnMap], fill: dict) -> list[str]:
    """What depends on several entries: each column produced once, one clock for the angles, sync columns."""
    problems = []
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
                problems.append(f"[columns {m.source!r}] sync copies {m.target}, which no column provides")
            elif ref.stream == m.stream:
                problems.append(f"[columns {m.source!r}] a sync column must be in another stream than "
                                f"{m.target} (both are in {m.stream!r})")
    syncs = [m.stream for m in maps if m.is_sync]
    for dup in sorted({s for s in syncs if syncs.count(s) > 1}):
        problems.append(f"stream {dup!r} has {syncs.count(dup)} sync columns; give one")
    return problems
