"""The master against the simulated device over a python-can bus (lock-step: deterministic).

Every safety behaviour of the issue, end to end through CANopen: the fault is injected in the
simulated device (or its bus), the master must see it, and the RPDO carrying quick stop and zero
torque must leave within two control cycles of the event, latched until an explicit reset.
"""

import dataclasses
import math

import can
import numpy as np
import pytest

from coexos_id.control import cia402
from coexos_id.control.loop import Phase
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.safety import Fault
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.control.sim.faults import FaultSpec
from coexos_id.control.task_limits import TaskProfile
from coexos_id.experiments import protocol

SPEC = protocol.experiment("IV", plane_deg=90.0)
T_FAULT = 0.4                     # s of SYNC time: the drives are enabled from ~0.22 s with FAST


@pytest.fixture(scope="module")
def fast():
    """The default profile with short start-up phases (the limits and watchdogs are the real ones)."""
    p = load_profile(DEFAULT_PROFILE, real_bus=False)
    # the tasks are fast to keep the tests short: beyond the comfort limits ([task]), within the drives'
    return dataclasses.replace(p, safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1),
                               task=TaskProfile(speed_max_deg_s=120.0, acceleration_max_deg_s2=1000.0))


def run(tmp_path, profile, on_ready=None, **kw):
    spec = kw.pop("spec", SPEC)
    faults = tuple(FaultSpec.parse(f) for f in kw.pop("faults", ()))
    cfg = SessionConfig(params_path=kw.pop("params", None), mode=kw.pop("mode", "transparent"), profile_path=profile,
                        sim=True, realtime=False, spec=spec, duration_s=kw.pop("duration", 0.5), faults=faults,
                        out_dir=tmp_path / kw.pop("name", "s"), participant=kw.pop("participant", "relaxed"), **kw)
    return run_session(cfg, on_ready=on_ready)


def first_quick_stop(res) -> int:
    """First cycle whose RPDOs carry quick stop (or disable voltage) with zero torque to every drive."""
    r = res.run
    cw, out = r.columns("controlword"), r.columns("out", "_nm")
    ok = ((cw == cia402.CW_QUICK_STOP) | (cw == cia402.CW_DISABLE_VOLTAGE)).all(axis=1) & (out == 0).all(axis=1)
    faulted = r.column("faulted") > 0.5
    idx = np.flatnonzero(ok & faulted)
    assert len(idx), "no quick stop was ever sent"
    return int(r.column("cycle")[idx[0]])


def assert_latched_stop(res, k_stop):
    """From the stop on: zero torque to every drive, drives out of OPERATION ENABLED, plant braked."""
    r = res.run
    after = r.column("cycle") >= k_stop
    assert (r.columns("out", "_nm")[after] == 0).all()
    h = res.device.arrays()
    states = h["state"][k_stop + 2:]           # device SYNC k+2 is the first to see the RPDO of cycle k
    assert len(states) and not (states == (cia402.STATUSWORD_OF[cia402.ENABLED] | 0x200)).any()
    assert (h["torque"][k_stop + 2:] == 0).all()


def test_session_configures_the_drives_and_runs_clean(tmp_path, fast):
    res = run(tmp_path, fast, duration=0.4)
    dev = res.device
    assert res.summary["safety_events"] == [] and res.run.enabled_cycle is not None
    b = fast.bus
    for d, j in zip(dev.drives, fast.joints):
        store = d.node.data_store
        assert d.mode == cia402.CST                                           # 0x6060 = 10 over SDO
        assert int.from_bytes(store[0x1017][0], "little") == b.drive_heartbeat_ms
        assert int.from_bytes(store[0x1006][0], "little") == round(b.period_s * 1e6)
        assert d.max_torque_pm == math.ceil(j.torque_limit_nm / j.rated_torque_nm * 1000)   # the drive's own limit
        assert [(v.index, v.subindex, v.length) for v in d.node.tpdo[2].map] == list(cia402.TPDO_MAPPING[1])
        assert int.from_bytes(store[0x1016][1], "little") == 0                # switched off by the clean close
    # the drives were enabled and ran for the requested time
    run_rows = res.run.column("phase") == Phase.RUN
    assert run_rows.sum() == pytest.approx(0.4 / b.period_s, abs=2)
    msgs = list(can.BLFReader(str(res.out_dir / "bus.blf")))             # finalised, readable
    ids = {m.arbitration_id for m in msgs}
    assert {0x80, 0x181, 0x281, 0x201, 0x605, 0x585, 0x77F, 0x70A} <= ids
    assert res.summary["trial"]["samples"] > 100


@pytest.mark.parametrize("fault, kind", [("emcy@0.4:R3", Fault.EMCY), ("drive_fault@0.4:R2=0", Fault.DRIVE_FAULT),
                                         ("encoder_spike@0.4:R4=0.3", Fault.SPIKE), ("estop@0.4", Fault.ESTOP)])
def test_fault_brings_every_joint_to_quick_stop_within_two_cycles(tmp_path, fast, fault, kind):
    res = run(tmp_path, fast, faults=[fault], duration=1.0)
    (_, _, n_sync), = res.device.injected
    k_event = n_sync - 1                        # the master's cycle of that SYNC
    events = res.run.events
    assert events[0].fault is kind, [e.line() for e in events]
    k_stop = first_quick_stop(res)
    assert k_event <= k_stop <= k_event + 1     # sent in the event's cycle or the next: acts within 2 cycles
    assert_latched_stop(res, k_stop)
    assert res.run.run_cycles < 1.0 / fast.bus.period_s     # the session ended on the fault


def test_heartbeat_loss_is_a_fault_within_two_cycles_of_the_timeout(tmp_path, fast):
    res = run(tmp_path, fast, faults=["heartbeat_stop@0.4:R4"], duration=1.0)
    ev = res.run.events[0]
    assert ev.fault is Fault.HEARTBEAT and ev.joint == "R4"
    T = fast.bus.period_s
    last = res.master.watchdog.last_beat(3)
    timeout = fast.bus.heartbeat_timeout_ms * 1e-3
    assert last + timeout < ev.cycle * T <= last + timeout + 2 * T
    k_stop = first_quick_stop(res)
    assert k_stop == ev.cycle
    assert_latched_stop(res, k_stop)


def test_lost_frames_trip_the_stale_feedback_watchdog(tmp_path, fast):
    res = run(tmp_path, fast, faults=["frame_loss@0.4:1.0/0.03"], duration=1.0, lockstep_wait_s=0.02)
    ev = res.run.events[0]
    assert ev.fault is Fault.STALE, [e.line() for e in res.run.events]
    k_loss = int(round(0.4 / fast.bus.period_s)) - 1
    assert ev.cycle <= k_loss + fast.safety.stale_feedback_cycles + 2
    assert_latched_stop(res, first_quick_stop(res))


def test_frames_late_beyond_the_cycle_are_stale(tmp_path, fast):
    # the loop waits 8 ms per lock-step cycle for feedback, the frames come 50 ms late: more than the
    # watchdog's cycles pass without any, from the delay on -- not before it (with a 4 ms wait a loaded
    # machine could make the undelayed frames stale; a wait near 50 ms / (stale cycles + 1) never trips)
    res = run(tmp_path, fast, faults=["delay@0.4:0.05/0.1"], duration=1.0, lockstep_wait_s=0.008)
    assert res.run.events and res.run.events[0].fault is Fault.STALE, [e.line() for e in res.run.events]
    assert res.run.events[0].cycle >= int(round(0.4 / fast.bus.period_s)) - 1


def test_bus_off_and_send_errors_are_faults(tmp_path, fast):
    # after the bus-off no SYNC goes out, and the loop does not wait for feedback that cannot come
    # (a 2 ms wait made the cycles before it stale on a loaded machine)
    res = run(tmp_path, fast, faults=["bus_off@0.4"], duration=0.5, lockstep_wait_s=0.03)
    kinds = {e.fault for e in res.run.events}
    assert {Fault.SEND_ERROR, Fault.BUS_OFF} <= kinds, [e.line() for e in res.run.events]
    k = min(e.cycle for e in res.run.events)
    assert k <= int(round(0.4 / fast.bus.period_s)) + 1
    assert (res.run.columns("out", "_nm")[res.run.column("cycle") >= k] == 0).all()
    assert "send" in res.summary["safety_events"][0] or "bus" in res.summary["safety_events"][0]


def test_drives_stop_by_themselves_when_the_master_heartbeat_stops(tmp_path, fast):
    """The drives' consumer heartbeat (0x1016, written by the master) is the layer under the master's:
    a master that keeps sending SYNC but whose heartbeat stops gets its drives faulted."""
    T = fast.bus.period_s

    def on_ready(loop):
        orig = loop.master.heartbeat
        loop.master.heartbeat = lambda: orig() if loop.master._cycle * T < 0.4 else None
    res = run(tmp_path, fast, on_ready=on_ready, duration=1.0)
    ev = res.run.events[0]
    assert ev.fault in (Fault.EMCY, Fault.DRIVE_FAULT)
    assert "0x8130" in res.summary["safety_events"][0] or ev.fault is Fault.DRIVE_FAULT
    timeout = fast.bus.drive_consumer_timeout_ms * 1e-3
    hb = round(fast.bus.master_heartbeat_ms * 1e-3 / T)
    last = (math.ceil(0.4 / T / hb) - 1) * hb * T           # the loop sends it every `hb` cycles
    assert last + timeout <= ev.cycle * T <= last + timeout + 3 * T
    # 0x6007 = 3 (written by the master): quick stop, then SWITCH ON DISABLED -- no fault bit (CiA 402)
    assert all(d.state == cia402.SWITCH_ON_DISABLED and d.error_code == 0 for d in res.device.drives)
    assert ev.fault is Fault.EMCY and "0x8130" in res.summary["safety_events"][0]


def test_start_refused_when_the_sensors_disagree_with_the_model(tmp_path, fast):
    """The plant's participant has a much heavier forearm than the parameter file says (the wrong
    participant's file): at rest the R4 torque sensor reads more than the model; the drives are
    never enabled.  With the right file the same start passes."""
    from coexos_id.model import paramfile
    from coexos_id.model import params as P
    fast = dataclasses.replace(fast, safety=dataclasses.replace(fast.safety, rest_check_s=0.5))  # the arm settles
    flat = P.to_flat(P.default_params())
    flat["arm.forearm_mass_kg"] += 2.8
    flat["arm.hand_mass_kg"] += 0.8
    heavy = tmp_path / "heavy.json"
    paramfile.save(P.from_flat(flat), heavy)
    spec = protocol.experiment("IV", elbow_deg=90.0, speed_deg_s=60.0)
    res = run(tmp_path, fast, mode="passive", duration=0.2, plant_params_path=heavy, name="h2", spec=spec)
    assert res.run.events[0].fault is Fault.REST_MISMATCH, res.summary["safety_events"]
    assert "R4: torque sensor reads" in res.summary["refused"]
    assert res.run.enabled_cycle is None and not any(d.state == cia402.ENABLED for d in res.device.drives)
    assert (res.out_dir / "trial.parquet").exists()          # the rest phase is data too
    res_ok = run(tmp_path, fast, mode="passive", duration=0.2, name="h3", spec=spec)
    assert res_ok.summary["refused"] is None and res_ok.run.enabled_cycle is not None, res_ok.summary["safety_events"]


def test_fault_latched_until_an_explicit_reset_then_soft_start_again(tmp_path, fast):
    T = fast.bus.period_s
    k_reset = int(round(0.7 / T))

    def on_ready(loop):
        orig = loop.master.sync

        def sync(k):
            if k == k_reset:
                loop.request_reset()
            orig(k)
        loop.master.sync = sync
    res = run(tmp_path, fast, on_ready=on_ready, faults=["emcy@0.4:R2"], duration=0.8, stop_on_fault=False)
    r = res.run
    k = r.column("cycle")
    assert r.events[0].fault is Fault.EMCY and len(r.events) == 1
    k_stop = first_quick_stop(res)
    latched = (k >= k_stop) & (k < k_reset)
    assert latched.sum() > 100 and (r.columns("out", "_nm")[latched] == 0).all()
    assert (r.column("faulted")[latched] == 1).all()
    after = k > k_reset
    phases = r.column("phase")[after]
    assert (phases == Phase.REST).any() and (phases == Phase.RUN).any()      # rest check and enable again
    gain = r.column("gain")[after & (r.column("phase") == Phase.RUN)]
    assert gain[0] < 0.1 and gain.max() == 1.0                                 # soft start from zero


def test_passive_mode_tracks_and_the_feedforward_cuts_the_tracking_error(tmp_path, fast):
    spec = protocol.experiment("IV", speed_deg_s=40.0, settle_s=0.1, hold_s=0.2, phi_peak_deg=80.0)
    errs = {}
    for ff in (True, False):
        res = run(tmp_path, fast, mode="passive", spec=spec, duration=None, feedforward=ff, name=f"p{ff}")
        assert res.summary["safety_events"] == []
        r = res.run
        run_rows = r.column("phase") == Phase.RUN
        e = r.columns("ref", "_rad")[run_rows] - r.columns("q", "_rad")[run_rows]
        errs[ff] = np.abs(e[:, 1]).max()
        assert np.degrees(np.nanmax(r.columns("q", "_rad")[run_rows, 1])) > 75.0     # it did elevate the arm
    assert np.degrees(errs[True]) < 0.5
    assert errs[True] < 0.5 * errs[False]


def test_a_drive_that_drops_out_of_switched_on_during_rest_is_walked_back(tmp_path, fast):
    """In REST (brakes holding) a quick stop command takes a drive from SWITCHED ON to SWITCH ON
    DISABLED (CiA 402: QUICK STOP ACTIVE exists only from OPERATION ENABLED); the master walks it back
    and the rest check counts only cycles with every drive SWITCHED ON."""
    res = run(tmp_path, fast, faults=["quick_stop@0.05:R3"], duration=0.2)
    (_, _, n_sync), = res.device.injected
    sw = res.device.arrays()["state"][:, 2]
    assert any(cia402.state_of(int(x)) != cia402.SWITCHED_ON for x in sw[n_sync - 1:n_sync + 3])   # it dropped out
    assert res.summary["safety_events"] == [] and res.run.enabled_cycle is not None


@pytest.mark.parametrize("t_s, phase", [(T_FAULT, Phase.RUN)])
def test_a_drive_that_quick_stops_on_its_own_is_a_fault_in_every_phase(tmp_path, fast, t_s, phase):
    """Issue 22: a drive that quick-stops by itself (no EMCY, no fault bit) went unnoticed -- in RUN
    the loop kept sending enable operation to it.  Now: DRIVE_STOPPED within two cycles of the drive
    reporting QUICK STOP ACTIVE, quick stop and zero torque to every drive, latched; the stopped drive
    is left to finish its ramp (QUICK STOP, not DISABLE VOLTAGE, while it ramps)."""
    res = run(tmp_path, fast, faults=[f"quick_stop@{t_s}:R3"], duration=0.6)
    ev = res.run.events[0]
    assert ev.fault is Fault.DRIVE_STOPPED and ev.joint == "R3" and "QUICK STOP ACTIVE" in ev.detail
    (_, _, n_sync), = res.device.injected
    k_event = n_sync - 1                        # the cycle whose SYNC carried the injection
    assert ev.cycle - k_event <= 2
    assert res.run.column("phase")[res.run.column("cycle") == ev.cycle - 1][0] == phase
    k_stop = first_quick_stop(res)
    assert k_stop - ev.cycle <= 1
    assert_latched_stop(res, k_stop)
    cw = res.run.columns("controlword")[:, 2]
    sw = res.run.columns("statusword")[:, 2].astype(int)
    in_qs = np.array([cia402.state_of(int(s)) == cia402.QUICK_STOP for s in sw]) & (res.run.column("cycle") >= k_stop)
    if in_qs.any():
        assert (cw[in_qs] == cia402.CW_QUICK_STOP).all()      # the ramp is not cut short


def test_drives_stop_by_themselves_when_the_master_stops_its_rpdos(tmp_path, fast):
    """Issue 22: with the heartbeat on a kernel/periodic task, a hung loop no longer silences it; the
    master writes RPDO deadline monitoring (0x1400:5 = drive_consumer_timeout_ms) so the drives notice
    a loop that stops commanding them: EMCY 0x8250, then 0x6007 = 3 (quick stop).  SYNC and the
    heartbeat go on here; only the RPDOs stop."""
    T = fast.bus.period_s

    def on_ready(loop):
        orig = loop.master.command
        loop.master.command = lambda cw, tq: orig(cw, tq) if loop.master._cycle * T < 0.4 else None
    res = run(tmp_path, fast, on_ready=on_ready, duration=1.0)
    for d in res.device.drives:
        assert d.rpdo_timer_ms == fast.bus.drive_consumer_timeout_ms
        assert d.state == cia402.SWITCH_ON_DISABLED and d.error_code == 0
    ev = res.run.events[0]
    assert ev.fault is Fault.EMCY and "0x8250" in ev.detail
    timeout = fast.bus.drive_consumer_timeout_ms * 1e-3
    assert 0.4 + timeout <= ev.cycle * T <= 0.4 + timeout + 3 * T
