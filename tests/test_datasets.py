"""Dataset layer: manifest, loader, validator, CSV import and time alignment (no MJX: synthetic arrays).

The synthetic trial follows the paper's protocol at 100 Hz (``protocol.reference``
sampled at 10 ms) with a play-operator d3 (hysteresis) and a gravity-like T2,
so the values sit where real trials sit and the validator's ranges are
exercised with physically meaningful data.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coexos_id.cli import main as cli
from coexos_id.data import align, csv_import, csv_mapping, datasets, schema, trialio
from coexos_id.data.problems import DatasetError, DatasetProblem
from coexos_id.experiments import protocol
from coexos_id.model import names

FS = 100.0
EXAMPLES = Path(__file__).resolve().parent.parent / "datasets" / "examples"


def play(u: np.ndarray, r: float) -> np.ndarray:
    """Play operator (backlash) of width 2r: the simplest rate-independent hysteresis."""
    y = np.empty_like(u)
    prev = u[0]
    for i, x in enumerate(u):
        prev = min(max(prev, x - r), x + r)
        y[i] = prev
    return y


def synthetic_columns(seed: int = 0, experiment: str = "I", fs: float = FS, t0: float = 0.0):
    """Columns of a plausible trial of the paper's protocol (SI), with sensor-like noise."""
    rng = np.random.default_rng(seed)
    spec = protocol.experiment(experiment, speed_deg_s=30.0, settle_s=0.5, hold_s=0.5)
    q, _, _ = protocol.reference(spec, 1.0 / fs)
    n = q.shape[0]
    t = t0 + np.arange(n) / fs
    phi = q[:, 1]
    lag = play(phi, math.radians(10.0))
    d3 = 0.095 * np.clip((lag - math.radians(40.0)) / math.radians(70.0), 0.0, 1.0) ** 1.5
    cols = {trialio.TIME: t}
    for i, j in enumerate(names.ACTIVE_JOINTS):
        cols[f"angle_{j}_rad"] = q[:, i]
        cols[f"ref_{j}_rad"] = q[:, i]
        base = 12.0 * np.sin(phi) + 2.0 if j == names.R2 else 0.3 * np.sin(phi) * (i + 1) / 5
        cols[f"torque_{j}_nm"] = base + rng.normal(0.0, 0.05, n)
    cols["d1_m"] = rng.normal(0.0, 1e-4, n)
    cols["d2_m"] = rng.normal(0.0, 1e-4, n)
    cols["d3_m"] = d3 + rng.normal(0.0, 1e-4, n)
    return cols, spec


def trial_meta(tid: str, spec, pid: str = "P01", fs: float = FS) -> dict:
    return {"trial": tid, "participant": pid, "experiment": spec.experiment, "plane_deg": spec.plane_deg,
            "elbow_deg": spec.elbow_deg, "locked": list(spec.locked), "strapped": list(spec.strapped),
            "sample_rate_hz": fs, "side": "right", "source": "test"}


def participant_doc(pid: str = "P01") -> dict:
    return {"id": pid, "side": "right", "sex": "male", "height_m": 1.77, "weight_kg": 72.0, "l0_m": 0.18,
            "upper_arm_length_m": 0.286}


def trial_doc(tid: str, spec, pid: str = "P01", fs: float = FS) -> dict:
    return {"id": tid, "participant": pid, "experiment": spec.experiment, "plane_deg": spec.plane_deg,
            "elbow_deg": spec.elbow_deg, "locked": list(spec.locked), "strapped": list(spec.strapped),
            "sample_rate_hz": fs, "file": f"trials/{tid}.parquet"}


def make_dataset(root: Path, n_trials: int = 2) -> Path:
    """A valid dataset: one participant, Experiments I and IV."""
    trials = []
    for k, exp in enumerate(("I", "IV")[:n_trials]):
        tid = f"P01_{exp}"
        cols, spec = synthetic_columns(k, exp)
        trialio.write_trial(root / "trials" / f"{tid}.parquet", cols, trial_meta(tid, spec))
        trials.append(trial_doc(tid, spec))
    doc = {"format": schema.FORMAT, "version": schema.FORMAT_VERSION, "name": "test",
           "participants": [participant_doc()], "trials": trials}
    (root / schema.MANIFEST).write_text(json.dumps(doc, indent=1))
    return root


@pytest.fixture(scope="module")
def valid_dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("valid"))


def copy_dataset(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------------------
# A valid dataset loads; its arrays are the file's, in SI, read-only

def test_valid_dataset_has_no_problems_and_loads(valid_dataset):
    assert datasets.validate(valid_dataset) == []
    ds = datasets.load(valid_dataset)
    assert [p.id for p in ds.manifest.participants] == ["P01"]
    tr = ds.trial("P01_I")
    cols, _ = synthetic_columns(0, "I")
    assert tr.angles_rad.shape == (cols["time_s"].size, 5) and tr.d_m.shape[1] == 3
    np.testing.assert_array_equal(tr.d_m[:, 2], cols["d3_m"])
    np.testing.assert_array_equal(tr.channel("ref_R2_rad"), cols["ref_R2_rad"])
    assert 0.09 < tr.d_m[:, 2].max() < 0.1                       # d3 peaks near the paper's 95 mm
    with pytest.raises(ValueError):
        tr.angles_rad[0, 0] = 1.0                                 # frozen arrays
    assert tr.info.condition().lock.tolist() == [1, 1, 0, 0, 0, 0]   # Experiment I locks P1, P2
    assert tr.participant.height_m == 1.77


def test_participant_base_params_take_the_measured_values(valid_dataset):
    part = datasets.load(valid_dataset).manifest.participant("P01")
    from coexos_id.model import params
    flat = params.to_flat(part.base_params())
    assert flat["arm.upper_arm_length_m"] == pytest.approx(0.286)
    assert flat["shoulder.l0_m"] == pytest.approx(0.18)
    default = params.to_flat(params.default_params(1.77, 72.0))
    assert flat["arm.forearm_length_m"] == pytest.approx(default["arm.forearm_length_m"])


# ---------------------------------------------------------------------------
# Each kind of problem is found and named: file, column, rows

def _one(problems, needle):
    hits = [p for p in problems if needle in str(p)]
    assert hits, f"no problem mentions {needle!r}: {[str(p) for p in problems]}"
    return hits[0]


def _col(problems, column):
    hits = [p for p in problems if p.column == column]
    assert hits, f"no problem for column {column}: {[str(p) for p in problems]}"
    return hits[0]


def rewrite(root: Path, tid: str, edit, meta_edit=None):
    path = root / "trials" / f"{tid}.parquet"
    cols, meta = trialio.read_trial(path)
    c = dict(cols)
    r = edit(c)
    cols = c if r is None else r
    if meta_edit:
        meta = meta_edit(dict(meta))
    meta = {k: v for k, v in meta.items() if k not in ("format", "version")}
    path.unlink()
    _write_raw(path, cols, meta)


def _write_raw(path: Path, cols: dict, meta: dict):
    """Write a Parquet trial without trialio's checks (to make corrupted files)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.table({c: pa.array(np.asarray(v, dtype=float)) for c, v in cols.items()})
    doc = {"format": trialio.FORMAT, "version": trialio.FORMAT_VERSION, **meta}
    pq.write_table(table.replace_schema_metadata({trialio.META_KEY: json.dumps(doc).encode()}), path)


def test_each_corruption_is_reported_with_file_column_and_rows(valid_dataset, tmp_path):
    root = copy_dataset(valid_dataset, tmp_path / "ds")

    def edit_i(c):
        c["d3_m"] = c["d3_m"].copy()
        c["d3_m"][[100, 101, 102]] = np.nan                          # NaN
        c["d3_m"][300] = 0.2                                         # 200 mm: outside 0-120 mm
        c["time_s"] = c["time_s"].copy()
        c["time_s"][50] = c["time_s"][49]                            # duplicated time stamp
        c["d1_mm"] = c.pop("d1_m") * 1e3                             # unit in the name
        c["junk"] = np.zeros_like(c["time_s"])                       # extra channel
        del c["torque_R5_nm"]                                        # missing channel
    rewrite(root, "P01_I", edit_i, lambda m: {**m, "experiment": "II"})

    def edit_iv(c):
        c["time_s"] = c["time_s"] * 2.0                              # 50 Hz, manifest says 100
        c["angle_R2_rad"] = np.degrees(c["angle_R2_rad"])            # degrees in a _rad column
        c["torque_R2_nm"] = c["torque_R2_nm"].copy()
        c["torque_R2_nm"][7] = np.inf
    rewrite(root, "P01_IV", edit_iv)
    probs = datasets.validate(root)
    text = "\n".join(map(str, probs))
    f1 = str(root / "trials" / "P01_I.parquet")
    assert _one(probs, "non-finite").rows == (100, 101, 102) and _one(probs, "NaN").file == f1
    p = _one(probs, "outside [-0.005, 0.125]")
    assert p.column == "d3_m" and p.rows == (300,)
    assert _one(probs, "duplicated time").rows == (50,)
    assert "unit mismatch: the schema has 'd1_m'" in _col(probs, "d1_mm").message
    assert "found 'd1_mm'" in _col(probs, "d1_m").message
    assert _one(probs, "column junk").message.startswith("unknown channel")
    assert _one(probs, "torque_R5_nm").message.startswith("missing")
    assert "experiment = 'II'" in text and "manifest says 'I'" in text
    assert "disagrees with the manifest's sample_rate_hz = 100" in text
    assert "looks like degrees" in _one(probs, "column angle_R2_rad").message
    assert _one(probs, "inf").rows == (7,)
    assert len({p.file for p in probs}) == 2


def test_time_going_backwards_and_gaps(valid_dataset, tmp_path):
    root = copy_dataset(valid_dataset, tmp_path / "ds")

    def edit(c):
        t = c["time_s"].copy()
        t[200], t[201] = t[201], t[200]                              # swapped rows
        t[400:] += 0.05                                              # 5 dropped samples
        c["time_s"] = t
    rewrite(root, "P01_I", edit)
    probs = datasets.validate(root)
    assert _one(probs, "backwards").rows == (201,)
    gap = _one(probs, "gap")
    assert gap.rows == (200, 202, 400) and "6.0 sample periods" in gap.message   # the swap spans 2 periods


def test_manifest_problems_are_all_reported(valid_dataset, tmp_path):
    root = copy_dataset(valid_dataset, tmp_path / "ds")
    doc = json.loads((root / schema.MANIFEST).read_text())
    doc["participants"][0]["height_m"] = 177                     # centimetres
    doc["participants"][0]["weight_g"] = 72000                   # unit in the field name
    doc["participants"].append({"id": "P02", "side": "up", "sex": "male"})
    doc["trials"][0]["participant"] = "P09"                      # unknown participant
    doc["trials"][1]["locked"] = ["P7"]
    doc["trials"].append(dict(doc["trials"][1], id="P01_I"))     # duplicate id
    (root / schema.MANIFEST).write_text(json.dumps(doc))
    (root / "trials" / "stray.parquet").write_bytes((root / "trials" / "P01_I.parquet").read_bytes())
    probs = datasets.validate(root)
    text = "\n".join(map(str, probs))
    assert "looks like centimetres" in text
    assert "'weight_g'" in text and "'weight_kg' in SI" in text
    assert "side 'up'" in text and "missing field 'height_m'" in text
    assert "unknown participant 'P09'" in text
    assert "['P7'] not allowed" in text
    assert "'P01_I' appears 2 times" in text
    assert "stray.parquet: trial file not listed" in text
    with pytest.raises(DatasetError) as err:
        datasets.load(root)
    assert len(err.value.problems) == len(probs)


def test_validate_command_exit_codes(valid_dataset, tmp_path, capsys):
    assert cli.main(["validate", str(valid_dataset)]) == 0
    assert "ok (1 participant(s), 2 trial(s))" in capsys.readouterr().out
    root = copy_dataset(valid_dataset, tmp_path / "ds")
    (root / "trials" / "P01_IV.parquet").write_bytes(b"PAR1 not really")
    (root / schema.MANIFEST).write_text(
        (root / schema.MANIFEST).read_text().replace('"sample_rate_hz": 100.0', '"sample_rate_hz": NaN', 1))
    assert cli.main(["validate", str(root)]) == 1
    out = capsys.readouterr()
    assert "not valid JSON" in out.out and "1 problem(s)" in out.err
    (root / schema.MANIFEST).write_text((root / schema.MANIFEST).read_text().replace("NaN", "100.0"))
    assert cli.main(["validate", str(root)]) == 1
    assert "P01_IV.parquet: cannot be read as a trial" in capsys.readouterr().out
    assert cli.main(["validate", str(tmp_path / "nowhere")]) == 1


# ---------------------------------------------------------------------------
# Property-based: any corruption of a valid dataset -> problems (never a traceback, never a silent pass)

CORRUPTIONS = ("nan", "inf", "drop", "rename_unit", "extra", "dup_time", "backwards", "scale_mm", "rate",
               "meta", "truncate", "manifest_participant", "manifest_type", "negative_d3", "short")


def corrupt(root: Path, kind: str, data, tid: str):
    """Apply one corruption to trial ``tid`` (or the manifest); returns (text, column, row) a problem must match."""
    path = root / "trials" / f"{tid}.parquet"
    n = trialio.read_trial(path)[0]["time_s"].size
    row = data.draw(st.integers(1, n - 2))
    col = data.draw(st.sampled_from([c for c in trialio.REQUIRED if c != "time_s"]))
    if kind in ("nan", "inf"):
        def e(c):
            c[col] = c[col].copy()
            c[col][row] = np.nan if kind == "nan" else -np.inf
        rewrite(root, tid, e)
        return "non-finite", col, row
    if kind == "drop":
        rewrite(root, tid, lambda c: c.__delitem__(col))
        return "missing required channel", col, None
    if kind == "rename_unit":
        new = {"d3_m": "d3_mm", "angle_R2_rad": "angle_R2_deg", "torque_R1_nm": "torque_R1_nmm"}
        src = data.draw(st.sampled_from(sorted(new)))
        rewrite(root, tid, lambda c: c.__setitem__(new[src], c.pop(src)))
        return "unit mismatch", new[src], None
    if kind == "extra":
        name = data.draw(st.from_regex(r"\Ax_[a-z]{1,8}\Z"))
        rewrite(root, tid, lambda c: c.__setitem__(name, c["time_s"] * 0))
        return "unknown channel", name, None
    if kind == "dup_time":
        def e(c):
            c["time_s"] = c["time_s"].copy()
            c["time_s"][row] = c["time_s"][row - 1]
        rewrite(root, tid, e)
        return "duplicated time", "time_s", row
    if kind == "backwards":
        def e(c):
            c["time_s"] = c["time_s"].copy()
            c["time_s"][row] = c["time_s"][row - 1] - 0.001
        rewrite(root, tid, e)
        return "time goes backwards", "time_s", row
    if kind == "scale_mm":
        rewrite(root, tid, lambda c: c.__setitem__("d3_m", c["d3_m"] * 1000))
        return "looks like millimetres", "d3_m", None
    if kind == "rate":
        f = data.draw(st.sampled_from([0.5, 0.9, 1.1, 2.0]))
        rewrite(root, tid, lambda c: c.__setitem__("time_s", c["time_s"] * f))
        return "disagrees with the manifest's sample_rate_hz", "time_s", None
    if kind == "meta":
        key, val = data.draw(st.sampled_from([("plane_deg", 45.0), ("participant", "P02"), ("side", "left"),
                                              ("locked", []), ("sample_rate_hz", 50.0)]))
        rewrite(root, tid, lambda c: None, lambda m: {**m, key: val})
        return f"file metadata says {key} = ", key, None
    if kind == "truncate":
        raw = path.read_bytes()
        cut = data.draw(st.integers(0, len(raw) - 1))
        path.write_bytes(raw[:cut])
        return "cannot be read as a trial", None, None
    if kind == "negative_d3":
        rewrite(root, tid, lambda c: c.__setitem__("d3_m", c["d3_m"] - 0.02))
        return "outside", "d3_m", None
    if kind == "short":
        rewrite(root, tid, lambda c: {k: v[:5] for k, v in c.items()})
        return "only 5 row(s)", None, None
    doc = json.loads((root / schema.MANIFEST).read_text())
    if kind == "manifest_participant":
        k = [t["id"] for t in doc["trials"]].index(tid)
        doc["trials"][k]["participant"] = data.draw(st.text(min_size=1, max_size=8).filter(lambda s: s != "P01"))
        (root / schema.MANIFEST).write_text(json.dumps(doc))
        return "unknown participant", f"trial {tid}.participant", None
    # manifest_type: a participant field of the wrong type
    field = data.draw(st.sampled_from(["height_m", "weight_kg", "l0_m", "sex"]))
    doc["participants"][0][field] = data.draw(st.one_of(st.text(max_size=4), st.none(), st.booleans(),
                                                        st.lists(st.integers(), max_size=2)).filter(
        lambda v: v not in ("male", "female")))
    (root / schema.MANIFEST).write_text(json.dumps(doc))
    return "", f"participant P01.{field}", None


def _matches(p: DatasetProblem, text: str, column, row) -> bool:
    return (text in str(p) and (column is None or p.column == column)
            and (row is None or row in p.rows or p.n_rows > len(p.rows)))


FILE_CORRUPTIONS = tuple(k for k in CORRUPTIONS if not k.startswith("manifest"))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_corrupted_datasets_are_always_reported(valid_dataset, tmp_path, data):
    """Never a traceback, never a silent pass, and every corruption named with its column and row.

    Up to one corruption per trial file plus one of the manifest, on a trial the
    others leave alone (an invalid manifest entry hides its file's checks, and two
    corruptions of one file can hide each other, e.g. a NaN in a dropped column)."""
    root = copy_dataset(valid_dataset, tmp_path / "ds")
    tids = ["P01_I", "P01_IV"]
    n_files = data.draw(st.integers(0, 2))
    file_kinds = data.draw(st.lists(st.sampled_from(FILE_CORRUPTIONS), min_size=n_files, max_size=n_files))
    applied = [(k, corrupt(root, k, data, tid)) for k, tid in zip(file_kinds, tids)]
    clean = tids[n_files:]
    if not applied or (clean and data.draw(st.booleans())):
        if len(clean) == 2 and data.draw(st.booleans()):
            applied.append(("manifest_type", corrupt(root, "manifest_type", data, clean[0])))
        else:
            applied.append(("manifest_participant", corrupt(root, "manifest_participant", data, clean[-1])))
    problems = datasets.validate(root)              # must not raise
    assert problems, f"{applied}: silent pass"
    for kind, (text, column, row) in applied:
        assert any(_matches(p, text, column, row) for p in problems), \
            f"{kind}: ({text!r}, {column}, {row}) not in\n" + "\n".join(map(str, problems))
    with pytest.raises(DatasetError):
        datasets.load(root)


@settings(max_examples=40, deadline=None)
@given(doc=st.recursive(st.none() | st.booleans() | st.floats() | st.text(max_size=5),
                        lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                        max_leaves=12))
def test_arbitrary_manifest_json_never_crashes(tmp_path_factory, doc):
    root = tmp_path_factory.mktemp("m")
    (root / schema.MANIFEST).write_text(json.dumps(doc))
    problems = datasets.validate(root)
    assert problems


# ---------------------------------------------------------------------------
# Time alignment

def _delayed(cols, delay_s, columns):
    t = cols["time_s"]
    out = dict(cols)
    for c in columns:
        out[c] = np.interp(t - delay_s, t, cols[c])
    return out


@pytest.mark.parametrize("delay_ms", [-13.7, 0.0, 4.2, 21.0])
def test_sync_pair_recovers_the_delay_to_a_fraction_of_a_sample(delay_ms):
    cols, _ = synthetic_columns(3)
    rng = np.random.default_rng(1)
    copy = np.interp(cols["time_s"] - delay_ms * 1e-3, cols["time_s"], cols["angle_R2_rad"])
    copy = copy + rng.normal(0.0, 1e-3, copy.size)                  # 1 mrad of analog noise
    est = align.estimate_delay_pair(cols["time_s"], cols["angle_R2_rad"], copy)
    assert est.reliable and est.method == "sync-pair"
    assert est.delay_s * 1e3 == pytest.approx(delay_ms, abs=0.3)     # a 10 ms sample period


def test_sync_pair_without_motion_is_not_reliable():
    t = np.arange(500) / FS
    still = np.full(t.size, 0.7)
    est = align.estimate_delay_pair(t, still, still + 1e-4 * np.random.default_rng(0).normal(size=t.size))
    assert not est.reliable


def test_motion_model_estimate_is_never_marked_reliable():
    cols, _ = synthetic_columns(0)
    est = align.estimate_delay_motion(cols["time_s"], cols["angle_R2_rad"], cols["d3_m"])
    assert est.method == "motion-model" and not est.reliable


def test_shift_stream_undoes_a_delay():
    cols, _ = synthetic_columns(0)
    t = cols["time_s"]
    late = np.interp(t - 0.012, t, cols["angle_R2_rad"])
    back = align.shift_stream(t, late, 0.012)
    inner = slice(5, -5)
    assert np.max(np.abs(back[inner] - cols["angle_R2_rad"][inner])) < 1e-4


# ---------------------------------------------------------------------------
# CSV import through a mapping

MAPPING = """
format = "coexos-id/csv-mapping"
version = 1
[csv]
delimiter = ";"
skip_rows = 1
[time]
column = "t [ms]"
unit = "ms"
[columns]
{angles}
{torques}
"DW3 [mm]" = {{ to = "d3_m", unit = "mm", stream = "daq" }}
"DW2 [mm]" = {{ to = "d2_m", unit = "mm", stream = "daq" }}
{sync}
[fill]
d1_m = 0.0
"""


def write_lab_export(tmp: Path, delay_s: float, with_sync: bool, t0: float = 3.0):
    """A CSV in lab units (ms, deg, N*mm, mm), draw-wires on a DAQ clock late by ``delay_s``."""
    cols, spec = synthetic_columns(5, t0=t0)
    daq = _delayed(cols, delay_s, ["d2_m", "d3_m", "angle_R2_rad"])
    header = ["t [ms]"] + [f"{j} [deg]" for j in names.ACTIVE_JOINTS] + [f"T{j} [Nmm]" for j in names.ACTIVE_JOINTS] \
        + ["DW2 [mm]", "DW3 [mm]"] + (["DAQ R2 [deg]"] if with_sync else [])
    rows = np.column_stack([cols["time_s"] * 1e3] + [np.degrees(cols[f"angle_{j}_rad"]) for j in names.ACTIVE_JOINTS]
                           + [cols[f"torque_{j}_nm"] * 1e3 for j in names.ACTIVE_JOINTS]
                           + [daq["d2_m"] * 1e3, daq["d3_m"] * 1e3]
                           + ([np.degrees(daq["angle_R2_rad"])] if with_sync else []))
    lines = ["# lab system v2 export"] + [";".join(header)] + [";".join(f"{v:.6f}" for v in r) for r in rows]
    (tmp / "export.csv").write_text("\n".join(lines) + "\n")
    mapping = MAPPING.format(
        angles="\n".join(f'"{j} [deg]" = {{ to = "angle_{j}_rad", unit = "deg" }}' for j in names.ACTIVE_JOINTS),
        torques="\n".join(f'"T{j} [Nmm]" = {{ to = "torque_{j}_nm", unit = "N*mm", stream = "torque_amp" }}'
                          for j in names.ACTIVE_JOINTS),
        sync='"DAQ R2 [deg]" = { sync = "angle_R2_rad", unit = "deg", stream = "daq" }' if with_sync else "")
    (tmp / "map.toml").write_text(mapping)
    return cols, spec


def _import(tmp, spec, align, new=True, tid="P01_I"):
    part = schema.ParticipantInfo("P01", "right", "male", 1.77, 72.0, 0.18) if new else None
    req = csv_import.ImportRequest(tmp / "ds", tid, "P01", spec, part, align=align)
    return csv_import.import_csv(tmp / "export.csv", tmp / "map.toml", req)


def test_csv_import_converts_units_and_estimates_the_daq_delay(tmp_path):
    truth, spec = write_lab_export(tmp_path, 0.0123, with_sync=True)
    info, imp = _import(tmp_path, spec, align=False)
    assert datasets.validate(tmp_path / "ds") == []
    tr = datasets.load(tmp_path / "ds").trial(info.id)
    np.testing.assert_allclose(tr.time_s, truth["time_s"] + 3.0 - 3.0, atol=1e-8)
    np.testing.assert_allclose(tr.torques_nm[:, 1], truth["torque_R2_nm"], atol=1e-6)     # N*mm -> N*m
    np.testing.assert_allclose(tr.angles_rad[:, 1], truth["angle_R2_rad"], atol=1e-7)     # deg -> rad
    assert np.all(tr.d_m[:, 0] == 0.0)                                                   # [fill]
    est = imp.estimates["daq"]
    assert est.reliable and est.delay_s == pytest.approx(0.0123, abs=3e-4)
    assert info.streams["daq"].delay_s == pytest.approx(est.delay_s, abs=1e-6)        # left in the file
    assert not imp.estimates["torque_amp"].reliable                                    # no sync: indicative
    assert info.delay_of("d3_m") == pytest.approx(0.0123, abs=3e-4) and info.delay_of("torque_R2_nm") == 0.0
    assert tr.file_meta["time_alignment"]["daq"]["applied"] is False


def test_csv_import_align_moves_the_daq_stream_onto_the_encoder_clock(tmp_path):
    truth, spec = write_lab_export(tmp_path, 0.0123, with_sync=True)
    info, imp = _import(tmp_path, spec, align=True)
    tr = datasets.load(tmp_path / "ds").trial(info.id)
    assert imp.applied["daq"] and info.streams["daq"].delay_s == 0.0
    lead, lag = imp.trimmed_rows
    assert lead == 0 and lag == 3                                # 12.3 ms at 100 Hz -> 2 samples + 1
    ref = truth["d3_m"][: truth["time_s"].size - lag]
    before = np.interp(truth["time_s"] - 0.0123, truth["time_s"], truth["d3_m"])[: ref.size]
    err_aligned = np.abs(tr.d_m[:, 2] - ref).max()
    err_raw = np.abs(before - ref).max()
    assert err_aligned < 0.25 * err_raw                          # the 12 ms lag is mostly gone


def test_csv_import_refuses_bad_data_and_names_every_problem(tmp_path):
    _, spec = write_lab_export(tmp_path, 0.0, with_sync=False)
    lines = (tmp_path / "export.csv").read_text().splitlines()
    cells = lines[10].split(";")
    cells[12] = "nan"                                            # DW3 of data row 8
    lines[10] = ";".join(cells)
    lines[20] = lines[19]                                        # duplicated row (data row 18)
    (tmp_path / "export.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as err:
        _import(tmp_path, spec, align=False)
    text = "\n".join(map(str, err.value.problems))
    assert "column d3_m, row 8: 1 non-finite" in text and "column time_s, row 18: 1 duplicated" in text
    assert not (tmp_path / "ds").exists()                        # nothing written


def test_mapping_errors_name_the_entry(tmp_path):
    write_lab_export(tmp_path, 0.0, with_sync=False)
    text = (tmp_path / "map.toml").read_text()
    bad = text.replace('to = "d3_m", unit = "mm"', 'to = "d3_m", unit = "deg"').replace(
        'd1_m = 0.0', 'd1_m = 0.0\nd9_m = 1.0')
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(csv_mapping.MappingError) as err:
        csv_mapping.read_mapping(tmp_path / "bad.toml")
    msg = str(err.value)
    assert "'DW3 [mm]'" in msg and "unit 'deg' is a unit of angle; d3_m needs one of length" in msg
    assert "[fill] 'd9_m' is not a data column" in msg


def test_import_csv_command_and_existing_trial(tmp_path, capsys):
    _, spec = write_lab_export(tmp_path, 0.008, with_sync=True)
    argv = ["import-csv", str(tmp_path / "export.csv"), "--mapping", str(tmp_path / "map.toml"),
            "--dataset", str(tmp_path / "ds"), "--trial-id", "P01_I", "--participant", "P01", "--experiment", "I"]
    assert cli.main(argv) == 2                                   # unknown participant
    assert "unknown participant 'P01'" in capsys.readouterr().err
    new = ["--side", "right", "--sex", "male", "--height", "1.77", "--weight", "72", "--l0", "0.18"]
    assert cli.main(argv + new) == 0
    out = capsys.readouterr().out
    assert "stream 'daq': delay +8.0" in out and "sync-pair" in out
    assert cli.main(argv) == 2 and "--overwrite" in capsys.readouterr().err
    assert cli.main(argv + ["--overwrite", "--align"]) == 0
    assert cli.main(["validate", str(tmp_path / "ds")]) == 0


def test_bundled_example_mapping_imports(tmp_path):
    """datasets/examples: the documented mapping reads the documented CSV."""
    info, imp = csv_import.import_csv(
        EXAMPLES / "lab_export.csv", EXAMPLES / "lab_mapping.toml",
        csv_import.ImportRequest(tmp_path / "ds", "EX_I", "EX", protocol.experiment("I"),
                                   schema.ParticipantInfo("EX", "right", "male", 1.77, 72.0, 0.18)))
    assert datasets.validate(tmp_path / "ds") == []
    assert imp.estimates["daq"].reliable
    doc = json.loads((EXAMPLES / "lab_export.truth.json").read_text())
    assert imp.estimates["daq"].delay_s == pytest.approx(doc["daq_delay_s"], abs=5e-4)


@settings(max_examples=40, deadline=None)
@given(doc=st.dictionaries(
    st.sampled_from(["format", "version", "csv", "time", "columns", "fill", "extra"]),
    st.recursive(st.booleans() | st.integers(-5, 5) | st.floats(allow_nan=False) | st.text(max_size=6),
                 lambda c: st.lists(c, max_size=3) | st.dictionaries(
                     st.sampled_from(["to", "sync", "unit", "scale", "stream", "column", "d3_m", "x"]), c,
                     max_size=4), max_leaves=10), max_size=6))
def test_arbitrary_mapping_files_give_a_mapping_error(tmp_path_factory, doc):
    import tomli_w
    path = tmp_path_factory.mktemp("map") / "m.toml"
    path.write_text(tomli_w.dumps({"format": "coexos-id/csv-mapping", "version": 1, **doc}))
    try:
        csv_mapping.read_mapping(path)
    except csv_mapping.MappingError as e:
        assert str(path) in str(e)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_csv_exports_are_refused_with_a_message(tmp_path, data):
    """A damaged export either imports cleanly or is refused with a trial/dataset error, never a traceback."""
    import tempfile
    root = Path(tempfile.mkdtemp(dir=tmp_path))
    _, spec = write_lab_export(root, 0.005, with_sync=True)
    text = (root / "export.csv").read_text()
    pos = data.draw(st.integers(0, len(text) - 1))
    junk = data.draw(st.sampled_from(["", "x", ";;", "\n", "nan", "1e999", "-", "\n1;2;3\n"]))
    cut = data.draw(st.integers(0, 40))
    (root / "export.csv").write_text(text[:pos] + junk + text[pos + cut:])
    try:
        _import(root, spec, align=data.draw(st.booleans()))
    except trialio.TrialFileError as e:       # DatasetError and MappingError are TrialFileErrors
        assert str(e)
    else:
        assert datasets.validate(root / "ds") == []


def _import_argv(tmp_path, *extra):
    write_lab_export(tmp_path, 0.0, with_sync=False)
    return ["import-csv", str(tmp_path / "export.csv"), "--mapping", str(tmp_path / "map.toml"),
            "--dataset", str(tmp_path / "ds"), "--trial-id", "P01_II", "--participant", "P01", "--experiment", "II",
            "--side", "right", "--sex", "male", "--height", "1.77", "--weight", "72", "--l0", "0.18", *extra]


@pytest.mark.parametrize("plane, words", [("nan", "not a finite number"), ("inf", "not a finite number"),
                                          ("500", "outside -30..135"), ("-31", "outside -30..135")])
def test_import_csv_refuses_an_impossible_plane_and_writes_nothing(tmp_path, capsys, plane, words):
    """`--plane nan` used to write "plane_deg": NaN into manifest.json, unreadable to every later command."""
    with pytest.raises(SystemExit) as e:                       # a usage error: argparse's one line, exit 2
        cli.main(_import_argv(tmp_path, "--plane", plane))
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--plane" in err and words in err and "Traceback" not in err
    assert not (tmp_path / "ds").exists()


def test_manifest_writer_refuses_what_validate_rejects(tmp_path):
    """The library path (no command line): the manifest is checked before the trial file is written."""
    write_lab_export(tmp_path, 0.0, with_sync=False)
    part = schema.ParticipantInfo("P01", "right", "male", 1.77, 72.0, 0.18)
    for plane in (float("nan"), 500.0):
        spec = protocol.experiment("II", plane)
        req = csv_import.ImportRequest(tmp_path / "ds", "T", "P01", spec, part)
        with pytest.raises(DatasetError, match="plane_deg"):
            csv_import.import_csv(tmp_path / "export.csv", tmp_path / "map.toml", req)
        assert not (tmp_path / "ds").exists()


def test_import_csv_refuses_a_duplicated_mapped_column(tmp_path, capsys):
    argv = _import_argv(tmp_path)
    csv = tmp_path / "export.csv"
    lines = csv.read_text().splitlines()
    cols = lines[1].split(";")                                 # the header, under the banner line
    cols[-1] = cols[1]                                         # the last column's header repeats the second's
    lines[1] = ";".join(cols)
    csv.write_text("\n".join(lines) + "\n")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "more than once" in err and repr(cols[1]) in err and not (tmp_path / "ds").exists()


@pytest.mark.parametrize("rows", [0, 1])
def test_plot_of_a_trial_without_rows_is_a_clear_error(tmp_path, capsys, rows):
    f = tmp_path / "t.parquet"
    trialio.write_trial(f, {c: np.zeros(rows) for c in trialio.REQUIRED}, {})
    assert cli.main(["plot", str(f), "--out", str(tmp_path / "t.png")]) == 2
    err = capsys.readouterr().err
    assert "a plot needs at least 2" in err and str(f) in err and not (tmp_path / "t.png").exists()


def test_trial_metadata_holds_undefined_statistics_as_null(tmp_path):
    f = tmp_path / "t.parquet"
    trialio.write_trial(f, {c: np.zeros(3) for c in trialio.REQUIRED}, {"stats": {"median_s": float("nan")}})
    assert trialio.read_trial(f)[1]["stats"] == {"median_s": None}


def test_simulate_cohort_overwrite_replaces_only_its_own_output(tmp_path, capsys):
    """--overwrite never removes a dataset that simulate-cohort did not write (recognised by its manifest)."""
    from coexos_id.data import cohort
    ds = tmp_path / "out" / "dataset"
    ds.mkdir(parents=True)
    mine = json.dumps({"format": "coexos-id/dataset", "version": 1, "description": "my lab's data",
                       "participants": [], "trials": []})
    (ds / "manifest.json").write_text(mine)
    argv = ["simulate-cohort", "--participants", "1", "--seed", "0", "--out", str(tmp_path / "out"), "--overwrite"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "not written by coexos-id simulate-cohort" in err and "nothing was changed" in err
    assert (ds / "manifest.json").read_text() == mine and sorted(p.name for p in ds.iterdir()) == ["manifest.json"]
    (ds / "manifest.json").write_text(json.dumps({"description": "made by `coexos-id simulate-cohort --seed 0`"}))
    assert cohort.written_by_cohort(ds) and not cohort.written_by_cohort(tmp_path / "out" / "truth.json")
