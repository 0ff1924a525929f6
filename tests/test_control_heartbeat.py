"""Issue 22, finding 1: nothing may pause the master's heartbeat between its first frame and the end
of the session.  Deterministic: what is checked is that no full collection can run after the
heartbeat starts and that the heartbeat is on the interface's own cyclic sender -- never a
wall-clock bound."""

import dataclasses
import gc
import threading

import can
import pytest

from coexos_id.control import cia402
from coexos_id.control.bus import Master
from coexos_id.control.buslog import LoggingBus
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.control.sim.vbus import QuickVirtualBus
from coexos_id.experiments import protocol


@pytest.fixture(scope="module")
def fast():
    p = load_profile(DEFAULT_PROFILE, real_bus=False)
    return dataclasses.replace(p, safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1))


def test_no_collection_can_run_after_the_master_heartbeat_starts(tmp_path, fast, monkeypatch):
    """Old code: ``ControlLoop.run`` called ``gc.collect()`` after ``Master.start`` (82-155 ms with the
    GIL held: the heartbeat thread fell silent beyond the drives' 50 ms consumer time)."""
    events = []
    real_collect, real_start = gc.collect, Master.start

    def collect(*a):
        events.append(("collect", a))
        return real_collect(*a)

    def start(self):
        real_start(self)
        events.append(("heartbeat", gc.isenabled()))
    monkeypatch.setattr(gc, "collect", collect)
    monkeypatch.setattr(Master, "start", start)
    seen = {}
    cfg = SessionConfig(params_path=None, mode="transparent", profile_path=fast, sim=True, realtime=False,
                        spec=protocol.experiment("IV", plane_deg=90.0), duration_s=0.1, out_dir=tmp_path / "s",
                        write_trial=False)
    res = run_session(cfg, on_ready=lambda loop: seen.update(gc_enabled=gc.isenabled()))
    assert res.run.enabled_cycle is not None
    k = [e[0] for e in events].index("heartbeat")
    assert "collect" in [e[0] for e in events[:k]], "the heap is collected (and frozen) before the heartbeat"
    assert [e for e in events[k + 1:] if e[0] == "collect"] == []
    # and no automatic collection either: the collector is off from the heartbeat on
    assert events[k] == ("heartbeat", False) and seen["gc_enabled"] is False


class _KernelTask(can.broadcastmanager.ThreadBasedCyclicSendTask):
    """Stands for an interface's own cyclic sender (socketcan's broadcast manager)."""


class _NativePeriodicBus(QuickVirtualBus):
    def _send_periodic_internal(self, msgs, period, duration=None, autostart=True, modifier_callback=None):
        return _KernelTask(self, threading.Lock(), msgs, period, duration, autostart=autostart)


def test_logging_bus_uses_the_interfaces_own_cyclic_sender(tmp_path):
    """Old code: the logging wrapper forced python-can's thread-based sender even on socketcan."""
    logged = []
    bus = LoggingBus(_NativePeriodicBus(f"hb-{tmp_path.name}"), logged.append)
    task = bus.send_periodic(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False), 0.01)
    try:
        assert isinstance(task, _KernelTask) and task.bus is bus.inner
    finally:
        task.stop()
    # an interface without one: the thread-based sender, through the wrapper (so its frames are logged)
    plain = LoggingBus(QuickVirtualBus(f"hb2-{tmp_path.name}"), logged.append)
    task = plain.send_periodic(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False), 0.01)
    try:
        assert type(task) is can.broadcastmanager.ThreadBasedCyclicSendTask and task.bus is plain
    finally:
        task.stop()
    bus.shutdown()
    plain.shutdown()


def test_real_time_heartbeat_stays_on_the_periodic_task(fast):
    """Old code: the loop's first ``heartbeat()`` stopped the periodic task and sent every heartbeat
    from the loop thread (a Python pause in the loop = a silent master)."""
    class Task:
        stopped = False

        def stop(self):
            self.stopped = True
    master = Master(fast, QuickVirtualBus("hb-rt"), sync_time=False)
    master._heartbeat_task = task = Task()
    master.heartbeat()
    assert not task.stopped and master._heartbeat_task is task
    lockstep = Master(fast, QuickVirtualBus("hb-ls"), sync_time=True)
    sent = []
    lockstep.network = type("N", (), {"send_message": lambda self, cid, data: sent.append((cid, data))})()
    lockstep._heartbeat_task = task2 = Task()
    lockstep.heartbeat()
    assert task2.stopped and sent == [(0x700 + fast.bus.master_node_id, bytes([cia402.NMT_OPERATIONAL]))]


def _quick_stop_sequence(ramp_cycles, T=0.002, quick_stop_s=0.2, standstill_bit=True):
    """A drive whose QUICK STOP ACTIVE lasts ``ramp_cycles`` (option 6: stays there with bit 10 set
    once stopped) against the master's fault rule; the controlwords the master sends, per cycle."""
    state, left, sent = cia402.ENABLED, ramp_cycles, []
    qs_k = -1
    for k in range(200):
        sw = cia402.STATUSWORD_OF[state] | (cia402.SW_TARGET_REACHED if state == cia402.QUICK_STOP and left <= 0
                                            and standstill_bit else 0)
        qs_k = (k if qs_k < 0 else qs_k) if state == cia402.QUICK_STOP else -1
        cw = cia402.fault_controlword(state, sw, (k - qs_k) * T, quick_stop_s)
        sent.append((state, cw))
        if state == cia402.QUICK_STOP:
            left -= 1
        state = cia402.drive_transition(state, cw)
        if state == cia402.SWITCH_ON_DISABLED:
            break
    return sent


def test_fault_rule_waits_for_the_quick_stop_ramp_before_disabling():
    """Old code: DISABLE VOLTAGE as soon as the drive reported QUICK STOP ACTIVE (power stage off,
    the ramp selected with 0x605A never ran)."""
    seq = _quick_stop_sequence(ramp_cycles=25)
    states = [s for s, _ in seq]
    assert states[0] == cia402.ENABLED and seq[0][1] == cia402.CW_QUICK_STOP
    in_qs = [cw for s, cw in seq if s == cia402.QUICK_STOP]
    # quick stop kept (zero torque) through the whole ramp, disable voltage once the drive stood still
    assert in_qs[:25] == [cia402.CW_QUICK_STOP] * 25 and in_qs[25:] == [cia402.CW_DISABLE_VOLTAGE]
    assert states[-1] == cia402.QUICK_STOP and len(seq) == 27
    # a drive that never reports standstill: disabled after the quick-stop time (0.2 s = 100 cycles)
    seq = _quick_stop_sequence(ramp_cycles=10**6, standstill_bit=False)
    in_qs = [cw for s, cw in seq if s == cia402.QUICK_STOP]
    assert in_qs.count(cia402.CW_QUICK_STOP) == 100 and in_qs[-1] == cia402.CW_DISABLE_VOLTAGE
    # every other state: disable voltage (never an enable, never a fault reset)
    for s in (cia402.FAULT, cia402.SWITCHED_ON, cia402.READY, cia402.SWITCH_ON_DISABLED, cia402.FAULT_REACTION):
        assert cia402.fault_controlword(s, cia402.STATUSWORD_OF[s], 0.0, 0.2) == cia402.CW_DISABLE_VOLTAGE


def test_largest_gaps_of_a_bus_log(tmp_path):
    """The benchmark's figure: the largest gap between consecutive frames of one COB-ID in a log."""
    from coexos_id.control.buslog import largest_gaps
    path = tmp_path / "b.blf"
    with can.BLFWriter(str(path)) as w:
        for k, t in enumerate([0.0, 0.01, 0.02, 0.13, 0.14]):
            w.on_message_received(can.Message(timestamp=100 + t, arbitration_id=0x77F, data=[5], is_extended_id=False))
            w.on_message_received(can.Message(timestamp=100 + t + 0.001, arbitration_id=0x080, data=[],
                                              is_extended_id=False))
    g = largest_gaps(path, (0x77F, 0x080, 0x181))
    assert g[0x77F]["frames"] == 5 and abs(g[0x77F]["largest_gap_s"] - 0.11) < 1e-6 and abs(g[0x77F]["at_s"] - 0.13) < 1e-6
    assert abs(g[0x080]["largest_gap_s"] - 0.11) < 1e-6
    assert g[0x181] == {"frames": 0, "largest_gap_s": None, "at_s": None}
