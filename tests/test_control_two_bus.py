"""Issue 22: the two-bus layout (``[bus] layout = "two"``): each channel's schedule checked on its own,
the master on two python-can buses, the simulated device serving each drive on its bus.

Lock-step on two in-process virtual channels: deterministic, no wall-clock bound.
"""

import dataclasses

import can
import numpy as np
import pytest

from coexos_id.control import bus_layout
from coexos_id.control.bus import Master, MasterError
from coexos_id.control.loop import ControlLoop, LoopConfig
from coexos_id.control.profile import CONTROLLER_DIR, DEFAULT_PROFILE, ProfileError, load_profile
from coexos_id.control.safety import EStopInput, SafetyLayer
from coexos_id.control.schedule import ScheduleError, check_schedule, schedule_us
from coexos_id.control.session import make_law
from coexos_id.control.sim.service import build_sim_device, start_pose
from coexos_id.control.sim.vbus import QuickVirtualBus
from coexos_id.experiments import protocol
from coexos_id.model import params as params_lib
from test_control_sync_task import KernelBus

TWO_BUS = CONTROLLER_DIR / "coexos_two_bus.toml"
SPEC = protocol.experiment("IV", plane_deg=90.0)


def _at(profile, hz, **bus):
    return dataclasses.replace(profile, bus=dataclasses.replace(profile.bus, sync_hz=float(hz), **bus))


def _split(profile, second=("R3", "R4", "R5")):
    return _at(profile, profile.bus.sync_hz, layout="two", second_bus_joints=tuple(second))


def test_two_bus_profile_fits_where_one_bus_does_not():
    two = load_profile(TWO_BUS)
    assert two.bus.layout == "two" and bus_layout.joint_buses(two) == (0, 0, 1, 1, 1)
    s = check_schedule(two)
    assert [b["joints"] for b in s["buses"]] == [["R1", "R2"], ["R3", "R4", "R5"]]
    for b in s["buses"]:
        assert b["total_us"] <= b["period_us"] and b["feedback_us"] <= b["feedback_wait_us"] and b["margin_us"] > 0
    one = _at(two, two.bus.sync_hz, layout="single", second_bus_joints=())
    with pytest.raises(ScheduleError, match=r"needs 18\d\d us .* period is 1250 us; use sync_hz <= 5\d\d or put the "
                                            r"drives on two buses"):
        check_schedule(one)
    # the default profile is unchanged: one bus, 500 Hz, its margin as before
    d = load_profile(DEFAULT_PROFILE)
    sd = schedule_us(d)
    assert d.bus.layout == "single" and len(sd["buses"]) == 1 and sd["total_us"] == pytest.approx(1896, abs=1)


def test_1khz_one_bus_and_two_buses_of_three_drives_do_not_fit():
    """The arithmetic behind the two-bus profile's rate: at 1 kHz five drives need ~1.9 ms on one
    channel, and a channel with three drives still needs 1,150 us (SYNC + TPDOs + compute + RPDOs)."""
    d = load_profile(DEFAULT_PROFILE)
    with pytest.raises(ScheduleError, match="put the drives on two buses"):
        check_schedule(_at(d, 1000))
    two = _split(_at(d, 1000, feedback_wait_fraction=0.85))
    s = schedule_us(two)
    first, second = s["buses"]
    assert first["total_us"] < 1000 < second["total_us"] == pytest.approx(1150, abs=2)
    with pytest.raises(ScheduleError, match=r"on bus 2 of 2 \(R3, R4, R5\) needs 115\d us"):
        check_schedule(two)
    # with the compute the bus is idle for under ~50 us it would fit: the budget, not the wire, decides
    check_schedule(_split(_at(d, 1000, feedback_wait_fraction=0.85, compute_budget_us=40.0)))


def test_layout_keys_are_checked(tmp_path):
    text = TWO_BUS.read_text()
    for f in ("cia402_drive.eds", "cia401_drawwire.eds"):
        (tmp_path / f).write_bytes((CONTROLLER_DIR / f).read_bytes())
    cases = {'second_bus_joints = ["R3", "R4", "R9"]': "second_bus_joints = \\['R3', 'R4', 'R9'\\]: joints are",
             'second_bus_joints = ["R1", "R2", "R3", "R4", "R5"]': "needs second_bus_joints: some joints, not all",
             'second_bus_joints = "R3"': "must be a list of names"}
    for k, (line, msg) in enumerate(cases.items()):
        p = tmp_path / f"p{k}.toml"
        p.write_text(text.replace('second_bus_joints = ["R3", "R4", "R5"]', line))
        with pytest.raises(ProfileError, match=msg):
            load_profile(p)
    p = tmp_path / "single.toml"
    p.write_text(text.replace('layout = "two"', 'layout = "single"'))
    with pytest.raises(ProfileError, match="second_bus_joints needs layout"):
        load_profile(p)
    p = tmp_path / "three.toml"
    p.write_text(text.replace('layout = "two"', 'layout = "three"'))
    with pytest.raises(ProfileError, match="layout = 'three' must be one of single, two"):
        load_profile(p)


class _Spy:
    """Every frame on one virtual channel (a third party on it)."""

    def __init__(self, channel):
        self.bus = QuickVirtualBus(channel)

    def ids(self) -> list[int]:
        out = []
        while (msg := self.bus.recv(0)) is not None:
            out.append(msg.arbitration_id)
        self.bus.shutdown()
        return out


def _lockstep(profile, channels, duration_s=0.2, master_buses=None):
    """A lock-step session of the transparent mode on ``channels`` (one per bus of the layout),
    built as ``session.run_session`` builds it, without files.  ``master_buses``: makes the master's
    buses on those channels once the device has booted (default: plain virtual buses)."""
    p = params_lib.default_params()
    law = make_law(profile, "transparent", p, SPEC)
    law.comp.terms(start_pose(SPEC), np.zeros(5), n_iter=40)
    dev = build_sim_device(profile, [QuickVirtualBus(c) for c in channels], p, SPEC, sync_time=True)
    dev.start()
    estop = EStopInput(profile.estop.timeout_ms * 1e-3, profile.estop.required)
    buses = master_buses() if master_buses else [QuickVirtualBus(c) for c in channels]
    master = Master(profile, buses, estop=estop, sync_time=True)
    loop = ControlLoop(profile, master, law, SafetyLayer(profile),
                       LoopConfig(mode="transparent", duration_s=duration_s, realtime=False, lockstep_wait_s=0.5),
                       estop=estop)
    try:
        master.connect()
        master.configure()
        master.start()
        res = loop.run()
    finally:
        master.close()
        dev.stop()
    return res, dev


@pytest.fixture(scope="module")
def fast():
    p = load_profile(TWO_BUS, real_bus=False).with_sync_hz(500)      # the simulated plant steps 1 ms
    return dataclasses.replace(p, bus=dataclasses.replace(p.bus, sync_source="loop"),
                               safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1))


def test_master_and_device_on_two_channels(tmp_path, fast):
    ch = [f"two-a-{tmp_path.name}", f"two-b-{tmp_path.name}"]
    spies = [_Spy(c) for c in ch]
    res, dev = _lockstep(fast, ch)
    r = res
    assert r.enabled_cycle is not None and r.events == [] and r.run_cycles > 0
    a, b = (s.ids() for s in spies)
    n_cycles = len(r.log)
    assert a.count(0x080) == b.count(0x080) == n_cycles == dev.sync_count      # a SYNC per bus per cycle
    for node in (1, 2):                          # R1, R2 (and the draw-wire module, 10) on the first channel
        assert {0x180 + node, 0x280 + node, 0x200 + node} <= set(a) and not {0x180 + node, 0x200 + node} & set(b)
    assert 0x18A in a and 0x18A not in b
    for node in (3, 4, 5):
        assert {0x180 + node, 0x280 + node, 0x200 + node} <= set(b) and not {0x180 + node, 0x200 + node} & set(a)
    assert 0x77F in a and 0x77F in b             # the master's heartbeat on both
    assert (r.column("fresh") == 1).all()


def test_two_channels_run_the_same_session_as_one(tmp_path, fast):
    """The layout is invisible to the control: same commands, same plant, cycle for cycle."""
    one = dataclasses.replace(fast, bus=dataclasses.replace(fast.bus, layout="single", second_bus_joints=()))
    r1, _ = _lockstep(one, [f"one-{tmp_path.name}"])
    r2, _ = _lockstep(fast, [f"two-a2-{tmp_path.name}", f"two-b2-{tmp_path.name}"])
    assert len(r1.log) == len(r2.log)
    np.testing.assert_array_equal(r1.columns("q", "_rad"), r2.columns("q", "_rad"))
    np.testing.assert_array_equal(r1.columns("out", "_nm"), r2.columns("out", "_nm"))


def test_two_channels_with_their_own_cyclic_sync(tmp_path, fast):
    """The shipped two-bus profile's SYNC: a cyclic task per channel (stand-ins for the broadcast
    manager, test_control_sync_task.py), the loop sending none; same session as the loop-driven one."""
    ref, _ = _lockstep(fast, [f"cy-a-{tmp_path.name}", f"cy-b-{tmp_path.name}"])
    periodic = dataclasses.replace(fast, bus=dataclasses.replace(fast.bus, sync_source="periodic"))
    ch = [f"cy-c-{tmp_path.name}", f"cy-d-{tmp_path.name}"]
    buses = []

    def make():
        buses.extend([KernelBus(ch[0], rpdos_per_cycle=2), KernelBus(ch[1], rpdos_per_cycle=3)])
        return buses
    res, dev = _lockstep(periodic, ch, master_buses=make)
    assert res.events == [] and res.skipped_ticks == 0 and (res.column("fresh") == 1).all()
    assert [b.syncs_via_send for b in buses] == [[], []]
    n = len(res.log)                             # (the tasks may send one SYNC more before they stop)
    assert n <= dev.sync_count <= n + 1 and all(n <= b.task.sent <= n + 1 for b in buses)
    np.testing.assert_array_equal(ref.columns("q", "_rad"), res.columns("q", "_rad"))
    np.testing.assert_array_equal(ref.columns("out", "_nm"), res.columns("out", "_nm"))


def test_master_refuses_a_bus_count_unlike_the_layout(fast):
    with pytest.raises(MasterError, match="layout = 'two' needs 2 CAN bus"):
        Master(fast, QuickVirtualBus("two-x"), sync_time=True).connect()
    with pytest.raises(ValueError, match="2 bus"):
        build_sim_device(fast, can.Bus(interface="virtual", channel="two-y"), params_lib.default_params(), SPEC,
                         plant="light")
