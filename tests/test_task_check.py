"""The controller's task check (control/task_check.py), the profile's [task] table, and `control --session`:
the paper's protocol passes; a move beyond a wall, too fast, too abrupt or too heavy is refused naming
the joint, before anything is written; a session's trials run one after the other in lock-step, each
into its own folder with its own condition."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from coexos_id.cli import main as cli
from coexos_id.control.profile import CONTROLLER_DIR, DEFAULT_PROFILE, ProfileError, load_profile
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.control.task_check import TaskError, task_problems
from coexos_id.control.task_limits import TaskProfile
from coexos_id.data import trialio
from coexos_id.experiments import protocol
from coexos_id.experiments import session_plan as sp
from coexos_id.model import names


@pytest.fixture(scope="module")
def profile():
    return load_profile(DEFAULT_PROFILE, real_bus=False)


def _trial(*moves, start=sp.Pose(), locked=("P1", "P2"), strapped=("upper_arm",)):
    return sp.SessionTrial("T1", locked, strapped, start, tuple(sp.Move(tuple(to.items()), v, h) for to, v, h in moves),
                           settle_s=0.2)


def test_the_papers_protocol_passes(profile):
    for trial in sp.paper_protocol(60.0).trials:              # I, II at 90 deg, III, IV locked (cut)
        assert task_problems(profile, trial) == [], trial.id
    specs = [protocol.experiment("II", plane_deg=0.0), protocol.experiment("III", elbow_deg=90.0),
             protocol.experiment("IV"), protocol.experiment("IV", released=True), protocol.experiment("IV", strapped=())]
    for spec in specs:
        assert task_problems(profile, spec) == [], spec


def test_a_move_beyond_a_wall_names_the_joint_the_time_and_the_limit(profile):
    problems = task_problems(profile, _trial(({"elevation_deg": 140.0}, 15.0, 0.2)))
    assert len(problems) == 1
    p = problems[0]
    assert p.startswith("R2 goes to 140.0 deg, beyond its virtual wall at 134.6 deg from t = ")
    assert "position_max_rad = 2.4" in p and "virtual_wall_rad = 0.05" in p
    t_cross = float(p.split("from t = ")[1].split(" s")[0])
    assert 0.2 + 140.0 / 15.0 * 0.5 < t_cross < 0.2 + 140.0 / 15.0          # late in the move


def test_too_fast_and_too_abrupt_moves_are_named(profile):
    fast = task_problems(profile, _trial(({"rotation_deg": 70.0}, 35.0, 0.0)))        # peak 1.875 x 35 deg/s
    assert len(fast) == 1 and fast[0].startswith("R3 moves at 65.6 deg/s") and "speed_max_deg_s = 60" in fast[0]
    abrupt = task_problems(profile, _trial(({"pronation_deg": 10.0}, 25.0, 0.0)))     # 5.77 x 25^2 / 10 deg/s^2
    assert len(abrupt) == 1 and abrupt[0].startswith("R5 accelerates at 36") and "acceleration_max_deg_s2" in abrupt[0]
    # the drive's own limit where it is the lower one
    slow_drive = dataclasses.replace(profile, joints=tuple(dataclasses.replace(j, velocity_limit_rad_s=0.5)
                                                           if j.name == "R3" else j for j in profile.joints))
    assert "joints.R3 velocity_limit_rad_s = 0.5" in task_problems(slow_drive, _trial(({"rotation_deg": 40.0}, 20.0, 0.0)))[0]
    # relaxed comfort limits: the same moves pass
    relaxed = dataclasses.replace(profile, task=TaskProfile(speed_max_deg_s=120.0, acceleration_max_deg_s2=500.0))
    assert task_problems(relaxed, _trial(({"rotation_deg": 40.0}, 45.0, 0.0), ({"pronation_deg": 10.0}, 25.0, 0.0))) == []


def test_a_task_that_needs_more_torque_than_the_drive_may_give_is_named(profile):
    weak = dataclasses.replace(profile, joints=tuple(dataclasses.replace(j, torque_limit_nm=10.0) if j.name == "R2" else j
                                                     for j in profile.joints))
    problems = task_problems(weak, _trial(({"elevation_deg": 90.0}, 15.0, 0.5)))
    assert len(problems) == 1 and problems[0].startswith("R2 needs ")
    assert "8.0 N*m = [task] torque_fraction 0.8 x joints.R2 torque_limit_nm 10" in problems[0]
    # only the part the run phase covers: the arm still hangs in the first 0.5 s
    assert task_problems(weak, _trial(({"elevation_deg": 90.0}, 15.0, 0.5)), duration_s=0.5) == []


def _short_profile(tmp_path, task: str = ""):
    """controller/coexos.toml with short start-up phases (and ``task`` replacing its [task] table)."""
    for f in ("cia402_drive.eds", "cia401_drawwire.eds"):
        shutil.copy(CONTROLLER_DIR / f, tmp_path / f)
    text = DEFAULT_PROFILE.read_text().replace("soft_start_s = 2.0", "soft_start_s = 0.1").replace(
        "rest_check_s = 0.5", "rest_check_s = 0.1")
    if task:
        head, rest = text.split("[task]")
        text = head + task + "\n" + rest[rest.index("\n# Per joint"):]
    (tmp_path / "short.toml").write_text(text)
    return tmp_path / "short.toml"


def test_the_task_table_is_optional_and_checked(tmp_path):
    path = _short_profile(tmp_path, task="")
    text = path.read_text()
    head, rest = text.split("[task]")
    path.write_text(head + rest[rest.index("\n# Per joint"):])
    assert load_profile(path, real_bus=False).task == TaskProfile()
    path.write_text(head + "[task]\nspeed_max_deg_s = 30\n" + rest[rest.index("\n# Per joint"):])
    assert load_profile(path, real_bus=False).task == TaskProfile(speed_max_deg_s=30)
    path.write_text(head + "[task]\nspeed_max = 30\ntorque_fraction = 2\n" + rest[rest.index("\n# Per joint"):])
    with pytest.raises(ProfileError) as e:
        load_profile(path, real_bus=False)
    assert "[task] unknown key 'speed_max'" in str(e.value) and "[task] torque_fraction = 2" in str(e.value)


def test_run_session_refuses_a_task_before_anything_is_opened(tmp_path, profile):
    trial = _trial(({"elevation_deg": 60.0}, 60.0, 0.0))
    cfg = SessionConfig(params_path=None, mode="passive", profile_path=profile, sim=True, realtime=False, spec=trial,
                        out_dir=tmp_path / "out", session=("plan.toml", "T1"))
    with pytest.raises(TaskError, match=r"trial T1 of plan.toml.*\n  R2 moves at"):
        run_session(cfg)
    assert not (tmp_path / "out").exists()
    # a mode without a reference has no task to check (it follows the participant)
    assert run_session(dataclasses.replace(cfg, mode="transparent", duration_s=0.05)).summary["refused"] is None


SESSION = """
[session]
name = "two"
[[trial]]
id = "A"
locked = ["P1", "P2"]
strapped = ["upper_arm"]
start = {plane_deg = 90.0, elbow_deg = 180.0}
settle_s = 0.1
[[trial.move]]
elevation_deg = 10.0
speed_deg_s = 15.0
[[trial]]
id = "B"
locked = []
strapped = ["upper_arm", "forearm"]
start = {plane_deg = 60.0, elbow_deg = 150.0}
settle_s = 0.1
[[trial.move]]
rotation_deg = 8.0
elbow_deg = 140.0
speed_deg_s = 15.0
"""


def test_control_runs_every_trial_of_a_session_into_its_own_folder(tmp_path, capsys):
    plan = tmp_path / "two.toml"
    plan.write_text(SESSION)
    prof = _short_profile(tmp_path)
    out = tmp_path / "ctl"
    argv = ["control", "--sim", "--lockstep", "--session", str(plan), "--profile", str(prof), "--out", str(out)]
    assert cli.main(argv) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "trial A: wrote" in printed and "trial B: wrote" in printed
    session = sp.load_session(plan)
    for t in session.trials:
        assert sorted(f.name for f in (out / t.id).iterdir()) == ["bus.blf", "control_log.parquet", "summary.json",
                                                                  "trial.parquet"]
        cols, meta = trialio.read_trial(out / t.id / "trial.parquet")
        assert meta["experiment"] == "designed" and meta["session"] == {"file": "two.toml", "trial": t.id}
        assert (meta["locked"], meta["strapped"]) == (list(t.locked), list(t.strapped))
        assert (meta["plane_deg"], meta["elbow_deg"]) == (t.plane_deg, t.elbow_deg)
        assert meta["protocol"]["move"] == [{**dict(m.to), "speed_deg_s": m.speed_deg_s, "hold_s": m.hold_s}
                                            for m in t.moves]
        q_end = np.degrees([cols[f"ref_{j}_rad"][-1] for j in names.ACTIVE_JOINTS])
        assert np.allclose(q_end, np.degrees(t.reference(0.002)[0][-1]), atol=1e-6)
        summary = json.loads((out / t.id / "summary.json").read_text())
        assert summary["safety_events"] == [] and summary["locked"] == list(t.locked)
    # B's passive joints were released: its draw-wires moved, A's locked ones did not
    d_a = trialio.read_trial(out / "A" / "trial.parquet")[0]["d1_m"]
    assert np.ptp(d_a) == 0.0
    assert cli.main(argv) == 2 and "pass --overwrite" in capsys.readouterr().err
    # The session's logs import and fit like any other trial: add-trial, validate, fit --check.
    ds = tmp_path / "ds"
    person = ["--side", "right", "--sex", "male", "--height", "1.77", "--weight", "72", "--l0", "0.18"]
    for k, t in enumerate(session.trials):
        extra = person if k == 0 else []
        assert cli.main(["add-trial", str(out / t.id / "trial.parquet"), "--dataset", str(ds), "--trial-id",
                         f"S_{t.id}", "--participant", "P01", *extra]) == 0, capsys.readouterr().err
    assert "session" in capsys.readouterr().out
    assert cli.main(["validate", str(ds)]) == 0, capsys.readouterr().out
    assert cli.main(["fit", str(ds), "--check"]) == 0, capsys.readouterr().err
    assert "2 trial(s) of 1 participant(s)" in capsys.readouterr().out
    # nothing is replaced without --overwrite, and a file that is not the tool's is refused with its name
    assert cli.main(["add-trial", str(out / "A" / "trial.parquet"), "--dataset", str(ds), "--trial-id", "S_A",
                     "--participant", "P01"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_control_refuses_a_session_beyond_the_limits_and_bad_options_before_writing(tmp_path, capsys):
    plan = tmp_path / "fast.toml"
    plan.write_text(SESSION.replace("elevation_deg = 10.0\nspeed_deg_s = 15.0", "elevation_deg = 60.0\nspeed_deg_s = 60.0"))
    out = tmp_path / "ctl"
    cases = [(["--sim", "--lockstep"], ["trial A of fast.toml", "R2 moves at"]),
             ([], ["needs --trial ID", "'A', 'B'"]),
             (["--sim", "--trial", "C"], ["fast.toml: no trial 'C'"]),
             (["--sim", "--experiment", "II"], ["--experiment cannot be used with it"])]
    for extra, words in cases:
        assert cli.main(["control", "--session", str(plan), "--out", str(out), *extra]) == 2
        err = capsys.readouterr().err
        assert all(w in err for w in words) and "Traceback" not in err, err
        assert not out.exists()
    plan.write_text(SESSION.replace("speed_deg_s = 15.0", "speed_deg_s = 200.0"))
    assert cli.main(["control", "--sim", "--session", str(plan), "--out", str(out)]) == 2
    assert "trial A move 1.speed_deg_s = 200 is outside 1-90" in capsys.readouterr().err and not out.exists()
    assert cli.main(["control", "--sim", "--trial", "A", "--out", str(out)]) == 2
    assert "give --session" in capsys.readouterr().err
