"""Issue 22: SYNC on the interface's kernel-timed cyclic task (``[bus] sync_source = "periodic"``).

Deterministic throughout: the SYNC frames are attributed to the object that sent them and counted
on the simulated device, the loop's cycles on the bus's SYNCs -- never a wall-clock bound.  The
stand-in for the SocketCAN broadcast manager (:class:`KernelBus`) sends SYNC k+1 as soon as the
RPDOs of cycle k are out (an ideally timed kernel on a machine with time to spare), so a lock-step
session on it is as reproducible as one with the loop's own SYNC.
"""

import dataclasses
import threading

import can
import numpy as np
import pytest

from coexos_id.control import cia402
from coexos_id.control.bus import Master
from coexos_id.control.buslog import LoggingBus
from coexos_id.control.cycle import CycleClock
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.control.sim import vbus
from coexos_id.control.sim.vbus import QuickVirtualBus
from coexos_id.experiments import protocol

RPDO_IDS = frozenset(0x200 + i for i in range(1, 128))


@pytest.fixture(scope="module")
def fast():
    p = load_profile(DEFAULT_PROFILE, real_bus=False)
    return dataclasses.replace(p, safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1))


def periodic(profile):
    return dataclasses.replace(profile, bus=dataclasses.replace(profile.bus, sync_source="periodic"))


class KernelSyncTask:
    """The broadcast manager's SYNC: its own thread, sends SYNC k+1 once every drive's RPDO of cycle
    k left the master (and loops each SYNC back to the master's socket, as the kernel does)."""

    def __init__(self, bus: "KernelBus", msg: can.Message):
        self.bus, self.msg, self.sent = bus, msg, 0
        self._stop = threading.Event()
        bus.task = self
        bus.release.release()                   # the first SYNC at once
        self.thread = threading.Thread(target=self._run, name="kernel-sync", daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.is_set():
            if not self.bus.release.acquire(timeout=0.01) or self._stop.is_set():
                continue
            frame = can.Message(arbitration_id=self.msg.arbitration_id, data=self.msg.data, is_extended_id=False)
            self.bus.queue.put(can.Message(timestamp=0.0, arbitration_id=frame.arbitration_id, data=b"",
                                           is_extended_id=False))           # the kernel's loopback first
            QuickVirtualBus.send(self.bus, frame)  # then the wire (not through the bus's own send)
            self.sent += 1

    def stop(self, *a):
        self._stop.set()
        self.thread.join(timeout=5)


class KernelBus(QuickVirtualBus):
    """A virtual bus with a cyclic sender of its own, as socketcan has; records every SYNC that goes
    through ``send`` (i.e. was sent by Python code of the session, not by the task)."""

    def __init__(self, *a, rpdos_per_cycle: int = 5, **kw):
        super().__init__(*a, **kw)
        self.rpdos_per_cycle = rpdos_per_cycle   # the drives on this bus
        self.release = threading.Semaphore(0)
        self.task = None
        self.rpdos = 0
        self.syncs_via_send = []

    def send(self, msg, timeout=None):
        if msg.arbitration_id == cia402.SYNC_COB_ID:
            self.syncs_via_send.append(threading.current_thread().name)
        super().send(msg, timeout)
        if msg.arbitration_id in RPDO_IDS and self.task is not None:
            self.rpdos += 1
            if self.rpdos % self.rpdos_per_cycle == 0:   # every drive's RPDO of the cycle: the next SYNC
                self.release.release()

    def _send_periodic_internal(self, msgs, period, duration=None, autostart=True, modifier_callback=None):
        if msgs[0].arbitration_id == cia402.SYNC_COB_ID:
            return KernelSyncTask(self, msgs[0])
        return super()._send_periodic_internal(msgs, period, duration, autostart, modifier_callback)


def _session(tmp_path, profile, name, monkeypatch=None):
    buses = []
    if monkeypatch is not None:
        def make(channel, **kw):
            buses.append(KernelBus(channel, **kw))
            return buses[-1]
        monkeypatch.setattr(vbus, "QuickVirtualBus", make)
    cfg = SessionConfig(params_path=None, mode="transparent", profile_path=profile, sim=True, realtime=False,
                        spec=protocol.experiment("IV", plane_deg=90.0), duration_s=0.2, out_dir=tmp_path / name,
                        write_trial=False)
    return run_session(cfg), buses


def test_periodic_sync_comes_from_the_task_and_nothing_else(tmp_path, fast, monkeypatch):
    """Old code: the loop sent every SYNC (``Master.sync`` in the loop thread): a pause of the loop
    delayed the drives' SYNC."""
    loop_sent = []
    real_sync = Master.sync
    monkeypatch.setattr(Master, "sync", lambda self, k: (loop_sent.append(k), real_sync(self, k)))
    res, buses = _session(tmp_path, periodic(fast), "periodic", monkeypatch)
    master_bus = buses[1]                        # _open_bus: the device's bus first, then the master's
    task, dev, r = master_bus.task, res.device, res.run
    assert res.master.periodic_sync and isinstance(task, KernelSyncTask)
    assert r.enabled_cycle is not None and res.summary["safety_events"] == [] and r.run_cycles > 0
    assert loop_sent == [] and master_bus.syncs_via_send == [] and buses[0].syncs_via_send == []
    # every SYNC the device stepped on is the task's; one per loop cycle, counted on the bus's SYNCs
    cycles = r.column("cycle").astype(int)
    np.testing.assert_array_equal(cycles, np.arange(len(cycles)))
    assert r.skipped_ticks == 0 and (r.column("fresh") == 1).all()
    assert task.sent == dev.sync_count and len(cycles) <= dev.sync_count <= len(cycles) + 1
    assert not task.thread.is_alive()            # stopped at the end of the loop


def test_periodic_lockstep_matches_the_loop_driven_session(tmp_path, fast, monkeypatch):
    """Same cycles, same commands, same plant: only who sends SYNC differs."""
    ref, _ = _session(tmp_path, fast, "loop")
    assert not ref.master.periodic_sync
    res, _ = _session(tmp_path, periodic(fast), "periodic", monkeypatch)
    a, b = ref.run, res.run
    assert len(a.log) == len(b.log) and a.enabled_cycle == b.enabled_cycle
    for col in ("q", "out"):
        np.testing.assert_array_equal(a.columns(col, "_rad" if col == "q" else "_nm"),
                                      b.columns(col, "_rad" if col == "q" else "_nm"))


def test_loop_keeps_sync_in_lockstep_without_a_kernel_task(fast):
    """A thread-based timer runs on the wall clock: in the lock-step simulation the loop keeps
    SYNC; in real time the thread-based sender takes it, reporting each SYNC before sending it."""
    lock = Master(periodic(fast), QuickVirtualBus("st-a"), sync_time=True)
    lock.connect()
    real = Master(periodic(fast), QuickVirtualBus("st-b"), sync_time=False)
    real.connect()
    native = Master(periodic(fast), KernelBus("st-c"), sync_time=True)
    native.connect()
    try:
        assert not lock.periodic_sync and lock.network.bus.on_sync is None
        assert real.periodic_sync and callable(real.network.bus.on_sync)
        assert native.periodic_sync and native.network.bus.on_sync is None    # seen as a received frame
        default = Master(fast, QuickVirtualBus("st-d"), sync_time=False)
        default.connect()
        assert not default.periodic_sync and default.network.bus.on_sync is None
        default.network.disconnect()
    finally:
        for m in (lock, real, native):
            m.network.disconnect()


def test_thread_based_sender_reports_sync_before_the_drives_can_see_it(tmp_path):
    """The cycle starts before the frame is on the bus: no TPDO can be counted in the old cycle."""
    rx = QuickVirtualBus(f"ob-{tmp_path.name}")
    bus = LoggingBus(QuickVirtualBus(f"ob-{tmp_path.name}"))
    seen = []
    bus.on_sync = lambda: seen.append(rx.recv(0))
    task = bus.send_periodic(can.Message(arbitration_id=cia402.SYNC_COB_ID, data=[], is_extended_id=False), 10.0)
    try:
        frame = rx.recv(5.0)                     # the first frame goes out at once
    finally:
        task.stop()
    assert frame is not None and frame.arbitration_id == cia402.SYNC_COB_ID
    assert seen == [None]                        # reported while nothing was on the bus yet
    bus.send(can.Message(arbitration_id=0x181, data=[0], is_extended_id=False))
    assert len(seen) == 1
    bus.shutdown()
    rx.shutdown()


def test_cycle_clock_counts_cycles_and_overruns_on_syncs():
    rx = np.full((1, 2), -1)
    c = CycleClock(rx)
    assert c.wait_sync(0, 0.0) is None
    for _ in range(3):
        c.begin()
    assert c.cycle == 2 and c.count == 3
    assert c.wait_sync(1, 0.0) == 2              # the loop waiting for cycle 1 learns it lost one
    assert c.wait_sync(3, 0.0) is None
    assert c.passed(1) and not c.passed(2)       # RPDOs of cycle 1 now leave after SYNC 2: a miss
    c.received(0, 0)
    assert not c.event.is_set()
    c.received(0, 0)                             # a repeat does not count
    assert not c.event.is_set()
    c.received(0, 1)
    assert c.wait_feedback(0.0) and (rx == 2).all()


def test_cycle_clock_two_buses_out_of_phase():
    """The second bus's SYNC (and its TPDOs) may be seen before the first bus's: they count for the
    cycle they belong to, whichever receive thread runs first."""
    rx = np.full((2, 2), -1)
    c = CycleClock(rx, n_buses=2)
    c.begin(bus=0)
    c.begin(bus=1)
    for k in (0, 1):
        c.received(0, k, 0)
        c.received(1, k, 1)
    assert c.cycle == 0 and c.wait_feedback(0.0)
    c.begin(bus=1)                               # bus 2's SYNC 1 and TPDOs first ...
    c.received(1, 0, 1)
    c.received(1, 1, 1)
    assert c.cycle == 0 and (rx[1] == 1).all()
    c.begin(bus=0)                               # ... then bus 1's: cycle 1 starts with two TPDOs in
    assert c.cycle == 1 and c.missing == 2 and not c.event.is_set()
    c.received(0, 0, 0)
    c.received(0, 1, 0)
    assert c.wait_feedback(0.0)
    c.begin(5)                                   # the loop's SYNC: every bus at its cycle
    assert c.bus_cycles == [5, 5] and c.missing == 4


def test_profile_sync_source(tmp_path, fast):
    from coexos_id.control.profile import ProfileError
    text = DEFAULT_PROFILE.read_text()
    bad = tmp_path / "p.toml"
    assert 'sync_source = "auto"' in text
    bad.write_text(text.replace('sync_source = "auto"', 'sync_source = "kernel"'))
    for f in ("cia402_drive.eds", "cia401_drawwire.eds"):
        (tmp_path / f).write_bytes((DEFAULT_PROFILE.parent / f).read_bytes())
    with pytest.raises(ProfileError, match=r"sync_source = 'kernel' must be one of loop, periodic, auto"):
        load_profile(bad)
    good = tmp_path / "q.toml"
    good.write_text(text.replace('sync_source = "auto"', 'sync_source = "periodic"'))
    assert load_profile(good).bus.sync_source == "periodic" and fast.bus.sync_source == "auto"


def test_auto_sync_source_is_the_kernel_task_only_where_the_interface_has_one():
    """``sync_source = "auto"``: periodic on a bus with a kernel cyclic task, the loop's SYNC elsewhere."""
    import types

    from coexos_id.control.bus import Master
    for native, expected in ((True, True), (False, False)):
        m = Master.__new__(Master)
        m.profile = types.SimpleNamespace(bus=types.SimpleNamespace(sync_source="auto"))
        m.sync_time = False
        m.periodic_sync = None
        bus = types.SimpleNamespace(native_periodic=native, on_sync=None)
        net = types.SimpleNamespace(bus=bus, subscribe=lambda *a: None)
        m.clock = types.SimpleNamespace(begin=lambda bus=0: None)
        m._observe_sync(net, 0)
        assert m.periodic_sync is expected
