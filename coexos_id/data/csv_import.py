"""Importing a lab system's CSV export into a dataset, through a documented column mapping.

The mapping file (``coexos_id.data.csv_mapping``) says which source column becomes which schema
column, in which unit, through which acquisition stream.  The stream that holds the angles is the
clock; the delay of every other stream is estimated (``coexos_id.data.align``): from its sync column
if it has one (reliable), else from the motion (indicative only).
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

from coexos_id.data import trialio
from coexos_id.data.align import (
    DelayEstimate,
    estimate_delay_motion,
    estimate_delay_pair,
    motion_channel,
    shift_stream,
)
from coexos_id.data.csv_mapping import Mapping, read_mapping
from coexos_id.data.dataset_add import ImportRequest, add_trial, check_request
from coexos_id.data.problems import DatasetError, DatasetProblem
from coexos_id.data.schema import (
    StreamInfo,
)
from coexos_id.data.validate import check_columns


@dataclasses.dataclass(frozen=True)
class Imported:
    """A converted trial: schema columns, streams with their delay estimates, and the rows trimmed."""
    columns: dict[str, np.ndarray]
    streams: dict[str, StreamInfo]
    estimates: dict[str, DelayEstimate]
    applied: dict[str, bool]
    sample_rate_hz: float
    trimmed_rows: tuple[int, int]
    problems: list[DatasetProblem]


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
        raise trialio.TrialFileError(f"{path}: cannot be read as CSV ({trialio.one_line(e)})") from None
    if dups := sorted({c for c in wanted if header.count(c) > 1}):
        raise trialio.TrialFileError(f"{path}: column(s) {dups} named in {mapping.path} appear more than once in "
                                     f"the CSV header (columns {[i + 1 for i, c in enumerate(header) if c in dups]}); "
                                     f"rename them so that each mapped column is unique")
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
        raise trialio.TrialFileError(f"{path}: {trialio.one_line(e)}{line_hint}") from None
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
    problems = check_columns(source, cols, fs)
    streams_cols: dict[str, list[str]] = {}
    for m in mapping.columns:
        if not m.is_sync:
            streams_cols.setdefault(m.stream, []).append(m.target)
    ref_stream = mapping.reference_stream
    estimates, applied = {}, {}
    if not problems:
        angles = np.stack([cols[c] for c in trialio.ANGLES], axis=1)
        motion = motion_channel(angles)
        for s, names_ in streams_cols.items():
            if s == ref_stream:
                continue
            if s in sync:
                target, copy = sync[s]
                estimates[s] = estimate_delay_pair(t, cols[target], copy)
            else:
                estimates[s] = estimate_delay_motion(
                    t, angles[:, motion], np.stack([cols[c] for c in names_], axis=1))
    trim = (0, 0)
    if align and estimates:
        lead = lag = 0
        for s, e in estimates.items():
            applied[s] = e.reliable
            if e.reliable:
                for c in streams_cols[s]:
                    cols[c] = shift_stream(t, cols[c], e.delay_s)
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
            streams[s] = StreamInfo(tuple(names_))
        elif e.reliable:                 # only reliable estimates reach the manifest; all are in the file meta
            left = 0.0 if applied.get(s) else e.delay_s
            streams[s] = StreamInfo(tuple(names_), round(left, 6), e.method, True)
        else:
            streams[s] = StreamInfo(tuple(names_))
    return Imported(cols, streams, estimates, applied, float(fs), trim, problems)


def _nominal_rate(t: np.ndarray) -> float:
    dt = np.diff(t[np.isfinite(t)])
    dt = dt[dt > 0]
    if dt.size == 0:
        return 1.0
    fs = 1.0 / float(np.median(dt))
    return float(f"{fs:.6g}")


def import_csv(csv_path: str | os.PathLike, mapping_path: str | os.PathLike, req: ImportRequest):
    """Convert a CSV export and add it to a dataset (trial file + manifest entry).

    Returns ``(TrialInfo, Imported)``.  Raises :class:`DatasetError`
    listing every problem of the converted data (nothing is written then).
    """
    csv_path = Path(csv_path)
    mapping = read_mapping(mapping_path)
    check_request(req)
    imp = convert(read_csv(csv_path, mapping), mapping, sample_rate_hz=req.sample_rate_hz, align=req.align,
                  source=str(csv_path))
    if imp.problems:
        raise DatasetError(imp.problems, csv_path)
    meta = {"source": f"coexos-id import-csv {csv_path.name}", "mapping": Path(mapping.path).name,
            "time_alignment": {s: {**e.as_json(), "applied": imp.applied.get(s, False)}
                               for s, e in imp.estimates.items()},
            "trimmed_rows": list(imp.trimmed_rows)}
    return add_trial(req, imp.columns, imp.sample_rate_hz, meta, imp.streams), imp
