"""Checks of trial files: channels, values, time and ranges, and their agreement with the manifest.

:func:`check_columns` needs no manifest (importers run it on converted columns); :func:`check_files`
reads every trial the manifest lists and reports each problem with its file, column and rows, and
every Parquet file in the dataset that no trial lists.
"""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path

import numpy as np

from coexos_id.data import trialio
from coexos_id.data.problems import DatasetProblem, rows_problem
from coexos_id.data.schema import MANIFEST, Manifest, ParticipantInfo, TrialInfo
from coexos_id.model import names

# Sample-rate agreement between the manifest and the time column (relative),
# and the spacing beyond which a step in time counts as a gap (in samples).
RATE_TOLERANCE = 0.01
GAP_SAMPLES = 1.5
MIN_ROWS = 10

# Margins on the physical ranges for sensor noise and calibration error.
ANGLE_MARGIN_RAD = math.radians(5.0)
DISPLACEMENT_MARGIN_M = 5e-3
TORQUE_LIMIT_NM = 200.0        # above any torque the drives can produce (Table 3 drives, HD gears)
CURRENT_LIMIT_A = 50.0
FORCE_LIMIT_N = 1000.0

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


def check_columns(file: str, columns: dict[str, np.ndarray],
                  sample_rate_hz: float | None = None) -> list[DatasetProblem]:
    """Every problem of one trial's columns (names, values, time, ranges); no manifest needed."""
    problems = []
    for c in trialio.REQUIRED:
        if c not in columns:
            similar = [k for k in columns if column_unit_hint(k) and column_unit_hint(k).split("'")[1] == c]
            extra = f" (found {similar[0]!r}: {column_unit_hint(similar[0])})" if similar else ""
            problems.append(DatasetProblem(file, f"missing required channel{extra}", c))
    for c in columns:
        if c not in trialio.COLUMNS:
            hint = column_unit_hint(c)
            problems.append(DatasetProblem(file, hint or "unknown channel; the schema's columns are listed in "
                                                  "datasets/README.md", c))
    lengths = {c: np.asarray(v).shape for c, v in columns.items()}
    if len(set(lengths.values())) > 1:
        problems.append(DatasetProblem(file, f"columns have different lengths {sorted(set(lengths.values()))}"))
        return problems
    n = next(iter(lengths.values()), (0,))[0] if lengths else 0
    if n < MIN_ROWS:
        problems.append(DatasetProblem(file, f"only {n} row(s); a trial needs at least {MIN_ROWS} samples"))
        if n == 0:
            return problems
    finite = {}
    for c, v in columns.items():
        v = np.asarray(v, dtype=float)
        bad = ~np.isfinite(v)
        finite[c] = ~bad
        if bad.any():
            kinds = "NaN" if np.isnan(v[bad]).all() else ("inf" if np.isinf(v[bad]).all() else "NaN/inf")
            problems.append(rows_problem(file, c, bad, f"{int(bad.sum())} non-finite value(s) ({kinds}); "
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
            problems.append(rows_problem(file, c, out, msg))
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


def _check_time(file: str, t: np.ndarray, fs: float | None) -> list[DatasetProblem]:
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
        problems.append(rows_problem(file, trialio.TIME, m, f"{int(dup.sum())} duplicated time stamp(s) "
                                                             f"(time must increase strictly)"))
    if back.any():
        m = np.zeros(t.size, bool)
        m[rows[1:][back]] = True
        problems.append(rows_problem(file, trialio.TIME, m, f"time goes backwards {int(back.sum())} time(s) "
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
        problems.append(DatasetProblem(file, f"sample rate {1 / median:.6g} Hz (median spacing {median:.6g} s) "
                                      f"disagrees with the manifest's sample_rate_hz = {fs:g}{hint}",
                                trialio.TIME))
        return problems
    gap = dt > GAP_SAMPLES * expected
    if gap.any():
        m = np.zeros(t.size, bool)
        m[rows[1:][gap]] = True
        longest = float(dt[gap].max())
        problems.append(rows_problem(file, trialio.TIME, m, f"{int(gap.sum())} gap(s) in time (dropped samples; "
                                                             f"longest {longest:.4g} s = {longest * fs:.1f} "
                                                             f"sample periods): resample or split the trial"))
    return problems


# File metadata that must agree with the manifest: (meta key, manifest source, field).
def _compare_meta(file: str, meta: dict, trial: TrialInfo,
                  part: ParticipantInfo | None) -> list[DatasetProblem]:
    problems = []
    if not isinstance(meta, dict):
        return [DatasetProblem(file, f"the trial metadata is a {type(meta).__name__}, expected a JSON object")]
    fmt = meta.get("format")
    if meta and fmt is not None and fmt != trialio.FORMAT:
        problems.append(DatasetProblem(file, f"metadata format {fmt!r} is not {trialio.FORMAT!r}"))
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
            problems.append(DatasetProblem(file, f"file metadata says {key} = {got!r}, the manifest says {want!r}; "
                                          f"fix whichever is wrong", key))
    return problems


def check_files(root: Path, manifest: Manifest) -> list[DatasetProblem]:
    """Every problem of the trial files ``manifest`` lists under ``root``, and of files it does not list."""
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
            problems.append(DatasetProblem(file, f"cannot be read as a trial: {str(e).removeprefix(file + ': ')}"))
            continue
        except Exception as e:  # noqa: BLE001 -- an untrusted file must not crash validation
            problems.append(DatasetProblem(file, f"cannot be read as a trial ({type(e).__name__}: {trialio.one_line(e)})"))
            continue
        problems += check_columns(file, cols, t.sample_rate_hz)
        problems += _compare_meta(file, meta, t, parts.get(t.participant))
        for name, st in t.streams.items():
            if missing := [c for c in st.columns if c not in cols]:
                problems.append(DatasetProblem(str(root / MANIFEST), f"stream {name!r} lists {missing}, which {file} "
                                                              f"does not have", f"trial {t.id}.streams"))
    for f in sorted(root.rglob("*.parquet")):
        if f.resolve() not in listed and not any(part.startswith(".") for part in f.relative_to(root).parts):
            problems.append(DatasetProblem(str(f), "trial file not listed in the manifest: add a trial entry for it "
                                            "or move it out of the dataset"))
    return problems
