"""Session files (experiments/session_plan.py) and the verbs that read them as data: the file's round
trip and its error messages, a paper trial as a session trial, ``simulate --session`` as a dataset
that validates and loads for the fit, and a designed trial in a manifest."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from coexos_id.cli import main as cli
from coexos_id.data import datasets, schema, trialio
from coexos_id.experiments import protocol
from coexos_id.experiments import session_plan as sp
from coexos_id.model import names

SMALL = """
[session]
name = "small"
[[trial]]
id = "S01"
locked = ["P1", "P2"]
strapped = ["upper_arm"]
start = {plane_deg = 90.0, elbow_deg = 180.0}
settle_s = 0.3
[[trial.move]]
elevation_deg = 30.0
rotation_deg = 10.0
speed_deg_s = 20.0
hold_s = 0.2
[[trial]]
id = "S02"
locked = []
strapped = ["upper_arm", "forearm"]
start = {plane_deg = 60.0, elbow_deg = 150.0}
settle_s = 0.3
[[trial.move]]
elbow_deg = 120.0
elevation_deg = 20.0
speed_deg_s = 15.0
hold_s = 0.2
"""


@pytest.fixture
def small(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    return path


def test_a_session_file_round_trips(small, tmp_path):
    s = sp.load_session(small)
    assert [t.id for t in s.trials] == ["S01", "S02"] and s.name == "small"
    assert s.trials[0].moves[0].to == (("elevation_deg", 30.0), ("rotation_deg", 10.0))
    again = sp.load_session(sp.write_session(tmp_path / "again.toml", s))
    assert again == s
    for a, b in zip(s.trials, again.trials):
        for x, y in zip(a.reference(0.002), b.reference(0.002)):
            assert np.array_equal(x, y)
    cond = s.trials[1].condition()
    assert np.asarray(cond.lock).sum() == 0 and np.asarray(cond.strapped).tolist() == [1.0, 1.0]


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.split("[[trial]]")[0], ["no [[trial]]"]),
    (lambda t: t.replace("hold_s = 0.2\n[[trial]]", "hold = 0.2\n[[trial]]"), ["trial S01 move 1", "'hold'"]),
    (lambda t: t.replace("rotation_deg = 10.0", "rotation_deg = 95.0"), ["trial S01 move 1.rotation_deg", "95"]),
    (lambda t: t.replace('id = "S02"', 'id = "S02"\nlokked = []'), ["trial S02", "'lokked'"]),
    (lambda t: t.replace("speed_deg_s = 15.0", 'speed_deg_s = "fast"'), ["trial S02 move 1.speed_deg_s"]),
    (lambda t: t.replace('start = {plane_deg = 60.0', 'start = {plane_deg = 200.0'), ["trial S02.start.plane_deg"]),
])
def test_a_bad_session_file_names_trial_move_and_field(small, edit, words):
    small.write_text(edit(SMALL))
    with pytest.raises(sp.SessionError) as e:
        sp.load_session(small)
    msg = str(e.value)
    assert str(small) in msg and all(w in msg for w in words), msg


def test_a_missing_trial_is_named():
    with pytest.raises(sp.SessionError, match=r"no trial 'S9'.*S01"):
        sp.Session((sp.SessionTrial("S01"),)).trial("S9")


@pytest.mark.parametrize("spec", [protocol.experiment("I"), protocol.experiment("II", plane_deg=0.0),
                                  protocol.experiment("III", elbow_deg=90.0, speed_deg_s=30.0, hold_s=0.5),
                                  protocol.experiment("IV", released=True, settle_s=0.2)])
def test_a_paper_trial_as_a_session_trial_has_the_same_reference(spec):
    t = sp.from_spec(spec, "x")
    assert t.experiment == spec.experiment and (t.locked, t.strapped) == (spec.locked, spec.strapped)
    for field in ("lock", "strapped"):
        assert np.array_equal(getattr(t.condition(), field), getattr(spec.condition(), field))
    for dt in (0.002, 0.01):
        for a, b in zip(protocol.reference(spec, dt), protocol.reference(t, dt)):
            assert np.array_equal(a, b)


def test_the_dataset_schema_knows_the_session_label():
    assert schema.EXPERIMENTS == (*protocol.EXPERIMENTS, sp.EXPERIMENT)
    assert schema.DESIGNED == sp.EXPERIMENT


def test_simulate_session_writes_a_dataset_that_validates_and_loads_for_the_fit(small, tmp_path, capsys):
    from coexos_id.identify.problem import raw_trials_from_dataset
    out = tmp_path / "ds"
    assert cli.main(["simulate", "--session", str(small), "--out", str(out), "--seed", "3"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert cli.main(["validate", str(out)]) == 0
    ds = datasets.load(out)
    assert [p.id for p in ds.manifest.participants] == ["P01"]
    assert [(t.id, t.experiment) for t in ds.manifest.trials] == [("S01", "designed"), ("S02", "designed")]
    raw = raw_trials_from_dataset(ds)
    assert [r.trial_id for r in raw] == ["S01", "S02"]
    assert raw[0].lock.tolist() == [1.0, 1.0, 0, 0, 0, 0] and raw[0].strapped.tolist() == [1.0, 0.0]
    assert raw[1].lock.sum() == 0 and raw[1].strapped.tolist() == [1.0, 1.0]
    cols, meta = trialio.read_trial(out / "trials" / "S02.parquet")
    assert meta["session"] == {"file": "small.toml", "trial": "S02"} and meta["seed"] == 3
    assert meta["timestep_s"] == 2.5e-4                   # simulate-cohort's step, not the model's 1 ms
    assert meta["protocol"]["move"][0]["elbow_deg"] == 120.0
    # the measured angles follow the session's reference: R4 = 180 - alpha goes 30 -> 60 deg
    r4 = np.degrees(cols["ref_R4_rad"])
    assert abs(r4[0] - 30.0) < 1e-6 and abs(r4[-1] - 60.0) < 1e-6
    assert np.abs(np.degrees(cols["angle_R4_rad"]) - r4).max() < 2.0
    # the sensor model is on: a torque bias and noise, draw-wire noise
    assert np.std(np.diff(cols["torque_R5_nm"])) > 0.01
    argv = ["simulate", "--session", str(small), "--out", str(out)]
    assert cli.main(argv) == 2 and "pass --overwrite" in capsys.readouterr().err
    assert cli.main(argv + ["--overwrite", "--seed", "4"]) == 0                 # its own output: replaced
    assert trialio.read_trial(out / "trials" / "S02.parquet")[1]["seed"] == 4


def test_simulate_session_refuses_to_replace_data_and_conflicting_options(small, tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    argv = ["simulate", "--session", str(small), "--out", str(out)]
    assert cli.main(argv) == 2 and "not empty; pass --overwrite" in capsys.readouterr().err
    assert cli.main(argv + ["--overwrite"]) == 2 and "not written by" in capsys.readouterr().err
    assert (out / "mine.txt").read_text() == "keep"
    assert cli.main(argv + ["--experiment", "II"]) == 2
    assert "--experiment cannot be used with it" in capsys.readouterr().err
    assert cli.main(argv + ["--speed", "30"]) == 2 and "--speed" in capsys.readouterr().err
    fresh = ["simulate", "--session", str(small), "--out", str(tmp_path / "ds2")]
    assert cli.main(fresh + ["--timestep", "0.0003"]) == 2     # 1 ms is not a whole number of them
    assert "give 1 ms divided by a whole number" in capsys.readouterr().err and not (tmp_path / "ds2").exists()
    assert cli.main(["simulate", "--out", str(tmp_path / "t.parquet"), "--timestep", "0.0005"]) == 2
    assert "--timestep is for --session" in capsys.readouterr().err
    shutil.rmtree(out)
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.replace("rotation_deg = 10.0", "rotation_deg = 95.0"))
    assert cli.main(["simulate", "--session", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "trial S01 move 1.rotation_deg" in err and "Traceback" not in err and not out.exists()


def test_a_designed_trial_in_a_manifest(tmp_path):
    """A manifest entry of a designed trial: accepted, its condition read; the paper's timing refused."""
    from coexos_id.data.manifest import parse_trial
    entry = {"id": "S01", "participant": "P01", "experiment": "designed", "plane_deg": 45.0, "elbow_deg": 120.0,
             "locked": ["P1"], "strapped": list(names.CUFFS), "sample_rate_hz": 100.0, "file": "trials/S01.parquet"}
    info, problems = parse_trial(entry, "trials[0]", "manifest.json", {"P01": "right"})
    assert problems == [] and info.experiment == "designed"
    assert np.asarray(info.condition().lock).tolist() == [1.0, 0, 0, 0, 0, 0]
    assert info.spec().plane_deg == 45.0 and info.spec().elbow_deg == 120.0
    _, problems = parse_trial({**entry, "protocol": {"speed_deg_s": 15.0}}, "trials[0]", "manifest.json",
                              {"P01": "right"})
    assert len(problems) == 1 and "trial S01.protocol" in str(problems[0]) and "I-IV" in str(problems[0])
    _, problems = parse_trial({**entry, "experiment": "V"}, "trials[0]", "manifest.json", {"P01": "right"})
    assert re.search(r"experiment 'V' must be one of .*designed", str(problems[0]))
    doc = json.dumps(entry)
    assert "designed" in doc
