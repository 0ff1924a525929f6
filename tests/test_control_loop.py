"""The control loop's rules (no JAX, no file I/O), the session's outputs, the CAN-log importer and the CLI."""

import dataclasses
import subprocess
import sys
import threading

import can
import numpy as np
import pytest

from coexos_id.cli import main as cli
from coexos_id.control import canlog, cia402
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.control.sim.faults import FaultSpec
from coexos_id.control.task_limits import TaskProfile
from coexos_id.data import trialio
from coexos_id.experiments import protocol
from coexos_id.model import names

SPEC = protocol.experiment("IV", released=True, speed_deg_s=40.0, settle_s=0.1, hold_s=0.1, phi_peak_deg=110.0)


@pytest.fixture(scope="module")
def fast():
    p = load_profile(DEFAULT_PROFILE, real_bus=False)
    # the tasks are fast to keep the tests short: beyond the comfort limits ([task]), within the drives'
    return dataclasses.replace(p, safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1),
                               task=TaskProfile(speed_max_deg_s=120.0, acceleration_max_deg_s2=1000.0))


_AUDIT = {"thread": None, "opened": []}


def _audit(event, args):
    if _AUDIT["thread"] is not None and threading.get_ident() == _AUDIT["thread"] and event in ("open", "os.open"):
        _AUDIT["opened"].append(args[0] if args else event)


@pytest.fixture(scope="module")
def watched(tmp_path_factory, fast):
    """One passive session (released passive joints, draw-wire on) with the loop thread watched: every
    Python and C function it calls, and every file it opens."""
    sys.addaudithook(_audit)
    seen = {"modules": set(), "c": set(), "c_names": set()}

    def prof(frame, event, arg):
        if event == "call":
            seen["modules"].add(frame.f_globals.get("__name__", ""))
        elif event == "c_call":
            seen["c"].add(getattr(arg, "__module__", None) or "")
            seen["c_names"].add(getattr(arg, "__name__", ""))

    def on_ready(loop):
        inner = loop._run                  # the cycles (run() wraps them with the GC off)

        def cycles():
            _AUDIT["thread"] = threading.get_ident()
            sys.setprofile(prof)
            try:
                return inner()
            finally:
                sys.setprofile(None)
                _AUDIT["thread"] = None
        loop._run = cycles
    out = tmp_path_factory.mktemp("watched")
    task_s = len(protocol.reference(SPEC, fast.bus.period_s)[0]) * fast.bus.period_s
    cfg = SessionConfig(params_path=None, mode="passive", profile_path=fast, sim=True, realtime=False, spec=SPEC,
                        duration_s=task_s + 0.2, out_dir=out / "s", faults=(FaultSpec.parse("delay@0:0.003"),))
    res = run_session(cfg, on_ready=on_ready)
    return res, seen


def test_the_loop_thread_calls_no_jax_and_opens_no_file(watched):
    res, seen = watched
    assert res.run.run_cycles > 200 and res.summary["safety_events"] == []
    assert any(m.startswith("coexos_id.control.compensation") for m in seen["modules"])   # the profiler saw the loop
    jax_calls = sorted(m for m in seen["modules"] | seen["c"] if m.split(".")[0] in ("jax", "jaxlib"))
    assert jax_calls == []
    assert _AUDIT["opened"] == []


def test_control_modules_do_not_import_jax():
    code = ("import sys; import coexos_id.control.loop, coexos_id.control.bus, coexos_id.control.safety, "
            "coexos_id.control.modes, coexos_id.control.compensation, coexos_id.control.cia402, "
            "coexos_id.control.sim, coexos_id.physics.forcelaws; "
            "print('jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


_NO_JAX_SESSION = """
import dataclasses, pickle, sys
import can, numpy as np
from coexos_id.control.bus import Master
from coexos_id.control.compensation import Compensator
from coexos_id.control.loop import ControlLoop, LoopConfig
from coexos_id.control.modes import ControlLaw
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.safety import EStopInput, SafetyLayer
from coexos_id.control.sim.device import SimDevice
from coexos_id.control.sim.plant import LightPlant
with open(sys.argv[1], "rb") as f:
    model, q0 = pickle.load(f)
prof = load_profile(DEFAULT_PROFILE, real_bus=False)
prof = dataclasses.replace(prof, safety=dataclasses.replace(prof.safety, rest_check_s=0.02, soft_start_s=0.02,
                                                             rest_tolerance_nm=50.0))
law = ControlLaw(prof, "transparent", Compensator(model))
law.comp.terms(q0, np.zeros(5), n_iter=40)
device = SimDevice(prof, can.Bus(interface="virtual", channel="nojax"), LightPlant(q0), sync_time=True)
device.start()
estop = EStopInput(prof.estop.timeout_ms * 1e-3, prof.estop.required)
master = Master(prof, can.Bus(interface="virtual", channel="nojax"), estop=estop, sync_time=True)
loop = ControlLoop(prof, master, law, SafetyLayer(prof), LoopConfig(mode="transparent", duration_s=0.1,
                   realtime=False, lockstep_wait_s=0.5), estop=estop)
try:
    master.connect()
    master.configure()
    master.start()
    result = loop.run()
finally:
    master.close()
    device.stop()
print(result.run_cycles, len(result.events), "jax" in sys.modules)
"""


def test_building_and_running_the_controller_imports_no_jax(tmp_path, default_params):
    """A Compensator built from the default parameters (given as the IdentifiedModel the parameter file
    becomes), its control law and the loop against the light simulated device, in a fresh process:
    the profile, the model, the equilibrium and every cycle run without JAX ever being imported."""
    import pickle

    from coexos_id.control.identified import IdentifiedModel
    model = IdentifiedModel.from_params(default_params)
    with open(tmp_path / "model.pkl", "wb") as f:
        pickle.dump((model, protocol.reference(SPEC, 0.01)[0][0]), f)
    out = subprocess.run([sys.executable, "-c", _NO_JAX_SESSION, str(tmp_path / "model.pkl")], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    run_cycles, n_events, jax_imported = out.stdout.split()[-3:]
    assert int(run_cycles) == 50 and int(n_events) == 0          # 0.1 s at 500 Hz, no safety event
    assert jax_imported == "False"


def test_session_writes_a_trial_that_equals_the_loop_and_the_plant(watched, fast):
    res, _ = watched
    cols, meta = trialio.read_trial(res.out_dir / "trial.parquet")
    assert meta["control_mode"] == "passive" and meta["experiment"] == "IV" and meta["locked"] == []
    assert set(trialio.REQUIRED) <= set(cols)
    # angles of the trial = what the loop saw, sample by sample (same SYNCs, same decoding).  On a
    # loaded machine a drive's TPDO can reach the bus log after the next SYNC; the importer then files it
    # under that SYNC (a TPDO carries no SYNC counter), so such a sample may hold the value of the cycle
    # beside it -- never anything else: every sample equals the loop's at k, k-1 or k+1, and almost all at k.
    r = res.run
    q_loop, fresh = r.columns("q", "_rad"), r.column("fresh") > 0
    k0 = int(np.argmax(fresh))                 # the trial starts at the first SYNC with every TPDO
    n = len(cols["time_s"])
    ok = fresh[k0:k0 + n]
    assert ok.mean() > 0.99
    for i, j in enumerate(names.ACTIVE_JOINTS):
        trial, loop = cols[f"angle_{j}_rad"][ok], q_loop[k0:k0 + n][ok, i]
        rows = np.arange(k0, k0 + n)[ok]
        near = [np.isclose(trial, q_loop[np.clip(rows + s, 0, len(q_loop) - 1), i], rtol=0, atol=1e-12)
                for s in (0, -1, 1)]
        assert np.logical_or.reduce(near).all(), j
        assert near[0].mean() > 0.97, (j, near[0].mean())
        assert np.abs(trial - loop).max() < 1e-3, j            # a neighbouring cycle: a few encoder counts
    # the draw-wire sensors show the released P3 moving with the elevation, as in the plant
    dev = res.device.arrays()
    assert np.ptp(cols["d3_m"]) > 2e-3
    assert abs(np.ptp(cols["d3_m"]) - np.ptp(dev["d"][:, 2])) < 2e-5            # 0.01 mm counts
    dt = np.diff(cols["time_s"])
    np.testing.assert_allclose(dt, fast.bus.period_s, rtol=1e-9)
    # the commanded pose is in the trial too (passive mode), and the device followed it
    run = (r.column("phase")[k0:k0 + n] == 2)
    np.testing.assert_allclose(cols["ref_R2_rad"][run], r.columns("ref", "_rad")[k0:k0 + n][run, 1], atol=1e-12)
    assert np.abs(cols["ref_R2_rad"] - cols["angle_R2_rad"]).max() < np.radians(1.0)
    assert np.isfinite(cols["ref_R1_rad"]).all()


def test_time_offsets_between_streams_are_measured(watched, tmp_path, fast):
    """The device's frames were delayed by 3 ms for the whole session: the importer's offsets of the
    drives' TPDOs show it; a session without the delay does not.

    The offsets are wall-clock times in the log: the machine's load adds to them in both sessions
    (a loaded CI run measured medians of 2.8 ms without the delay and 3.9 ms with it). The injected delay
    is a floor, load only adds: so the earliest frames of each stream are what tell the two apart. Not
    the very earliest of the delayed session: a frame that reaches the log after the next SYNC (the
    master had the rest of the cycle's feedback) is counted from that SYNC, so a rare drive frame shows
    an offset of 0.5 ms (seen 2026-12-17 in a fresh-clone run); its 5th percentile is the floor."""
    res, _ = watched
    imp = canlog.import_can_log(res.out_dir / "bus.blf", fast)
    off = imp.report["time_offsets"]
    drives = [f"{j}.tpdo{k}" for j in names.ACTIVE_JOINTS for k in (1, 2)]
    assert min(off[s]["p05_s"] for s in drives) >= 3e-3                  # 95 % of every drive's frames: no sooner
    assert off["draw_wire.tpdo1"]["median_s"] >= 3e-3
    cfg = SessionConfig(params_path=None, mode="transparent", profile_path=fast, sim=True, realtime=False,
                        spec=protocol.experiment("IV"), duration_s=0.2, out_dir=tmp_path / "nodelay")
    imp2 = canlog.import_can_log(run_session(cfg).out_dir / "bus.blf", fast)
    base = imp2.report["time_offsets"]
    # without the delay the earliest frames come within the cycle (0.4 ms here, unloaded)
    assert max(base[s]["min_s"] for s in drives) < min(off[s]["p05_s"] for s in drives) - 1.5e-3
    assert any("offset after SYNC" in line for line in imp.lines())


@pytest.mark.parametrize("suffix, writer", [(".asc", can.ASCWriter), (".log", can.CanutilsLogWriter)])
def test_asc_and_candump_logs_import_like_the_blf(watched, tmp_path, fast, suffix, writer):
    res, _ = watched
    msgs = list(can.BLFReader(str(res.out_dir / "bus.blf")))
    path = tmp_path / f"session{suffix}"
    w = writer(str(path))
    for m in msgs:
        w.on_message_received(m)
    w.stop()
    a = canlog.import_can_log(res.out_dir / "bus.blf", fast)
    b = canlog.import_can_log(path, fast)
    assert len(a.columns["time_s"]) == len(b.columns["time_s"])
    for c in trialio.REQUIRED:
        # text logs keep microseconds: only the interpolation over a rare gap can differ, by ~1e-9
        np.testing.assert_allclose(b.columns[c], a.columns[c], atol=1e-5 if c == "time_s" else 1e-8, err_msg=c)


def _frames(profile, n=40, drop=None, draw=True):
    """A synthetic log: n SYNCs with every drive's TPDOs (position = k counts)."""
    msgs, t = [], 100.0
    for k in range(n):
        t += profile.bus.period_s
        msgs.append(can.Message(timestamp=t, arbitration_id=0x80, data=b"", is_extended_id=False))
        for j in profile.joints:
            if drop and drop(k, j.name):
                continue
            msgs.append(can.Message(timestamp=t + 1e-4, arbitration_id=0x180 + j.node_id,
                                    data=cia402.TPDO1.pack(0x0227, 100), is_extended_id=False))
            msgs.append(can.Message(timestamp=t + 2e-4, arbitration_id=0x280 + j.node_id,
                                    data=cia402.TPDO2.pack(1000 + k, 0), is_extended_id=False))
        if draw:
            msgs.append(can.Message(timestamp=t + 3e-4, arbitration_id=0x180 + profile.draw_wire.node_id,
                                    data=cia402.DRAW_WIRE.pack(1, 2, 3 + k), is_extended_id=False))
    return msgs


def test_importer_interpolates_short_gaps_and_names_long_ones(fast, tmp_path):
    short = _frames(fast, drop=lambda k, j: j == "R3" and k in (10, 11))
    imp = canlog.import_can_log(tmp_path / "x.blf", fast, messages=short)
    cpr = fast.joints[2].encoder_counts_per_rev
    np.testing.assert_allclose(imp.columns["angle_R3_rad"][8:14] * cpr / (2 * np.pi), 1008 + np.arange(6), atol=1e-9)
    assert imp.report["interpolated"] == {"R3.tpdo1": 2, "R3.tpdo2": 2}
    long_gap = _frames(fast, drop=lambda k, j: j == "R3" and 10 <= k < 20)
    with pytest.raises(canlog.CanLogError, match=r"stream R3.tpdo\d .* gap of more than 5 samples at t = 0.0200 s"):
        canlog.import_can_log(tmp_path / "x.blf", fast, messages=long_gap)
    cut = canlog.import_can_log(tmp_path / "x.blf", fast, messages=long_gap, on_gap="truncate")
    assert len(cut.columns["time_s"]) == 10 and "gap in R3" in cut.report["truncated_reason"]


def test_importer_refuses_logs_it_cannot_read(fast, tmp_path):
    bad = tmp_path / "junk.blf"
    bad.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(canlog.CanLogError, match="junk.blf: not a readable .blf CAN log"):
        canlog.import_can_log(bad, fast)
    with pytest.raises(canlog.CanLogError, match="unknown log format '.txt'"):
        canlog.import_can_log(tmp_path / "a.txt", fast)
    with pytest.raises(canlog.CanLogError, match="no draw-wire frames .* --passive-locked"):
        canlog.import_can_log(tmp_path / "x.blf", fast, messages=_frames(fast, draw=False))
    locked = canlog.import_can_log(tmp_path / "x.blf", fast, messages=_frames(fast, draw=False), passive_locked=True)
    assert (locked.columns["d3_m"] == 0).all()
    other = [m for m in _frames(fast) if m.arbitration_id not in (0x181, 0x281)]
    with pytest.raises(canlog.CanLogError, match="no SYNC is followed by the TPDOs of all five drives"):
        canlog.import_can_log(tmp_path / "x.blf", fast, messages=other)


@pytest.mark.parametrize("argv, message", [
    (["control", "--mode", "transparent", "--sim"], "give --duration"),
    (["control", "--lockstep"], "need --sim"),
    (["control", "--sim", "--fault", "meltdown@1"], "unknown kind 'meltdown'"),
    (["control", "--sim", "--fault", "drive_fault@1:R9"], "unknown joint 'R9'"),
    (["import-can", "missing.blf", "--out", "x.parquet"], "missing.blf: no such CAN log"),
])
def test_cli_user_errors_are_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_cli_import_can_writes_a_trial_and_refuses_to_overwrite(watched, tmp_path, capsys):
    res, _ = watched
    out = tmp_path / "t.parquet"
    argv = ["import-can", str(res.out_dir / "bus.blf"), "--out", str(out), "--released"]
    assert cli.main(argv) == 0
    assert "offset after SYNC" in capsys.readouterr().out
    cols, meta = trialio.read_trial(out)
    assert meta["source"] == "coexos-id import-can" and meta["locked"] == [] and "time_offsets_s" in meta
    assert cli.main(argv) == 2 and "exists" in capsys.readouterr().err


def test_cli_control_on_a_bus_without_drives_names_the_node(tmp_path, capsys):
    argv = ["control", "--interface", "virtual", "--channel", f"empty-{tmp_path.name}", "--out", str(tmp_path / "o"),
            "--duration", "1"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "R1 (node 1) does not answer SDO" in err and "check power, wiring" in err


def test_bus_log_writes_every_frame_whatever_its_channel_name(tmp_path):
    from coexos_id.control.buslog import BusLog
    log = BusLog(tmp_path / "b.blf")
    for k, ch in enumerate(["coexos-sim-4f1a09873", "can0", None, 7]):
        log.on_message_received(can.Message(timestamp=1.0 + k, arbitration_id=0x181, data=bytes([k]), channel=ch))
    log.sent(can.Message(timestamp=5.0, arbitration_id=0x80, data=b""))
    log.close()
    msgs = list(can.BLFReader(str(tmp_path / "b.blf")))
    assert log.dropped == 0 and [m.arbitration_id for m in msgs] == [0x181] * 4 + [0x80]
    assert [m.data[0] for m in msgs[:4]] == [0, 1, 2, 3]
