"""Issue 22: the simulated drives as strict as a real CiA 301/402 drive where a master tested only
against them could rely on a deviation.  Each test fails on the old simulated drive.  The drive is
driven directly (SYNC by SYNC through ``latch_rpdo``; frames captured on a second virtual bus):
deterministic, no wall clock.  The whole device against the master is covered by
test_control_bus.py; ``canopen``'s own CiA 402 master walks it in test_control_reference_client.py."""

import dataclasses
import uuid

import can
import canopen
import pytest

from coexos_id.control import cia402
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.sim.drives import EMCY_HEARTBEAT, EMCY_PDO_LENGTH, SimDrive

T = 0.002


@pytest.fixture(scope="module")
def profile():
    return load_profile(DEFAULT_PROFILE, real_bus=False)


class Rig:
    """One simulated drive on a virtual bus, and a second bus that sees what it sends."""

    def __init__(self, profile, joint=0, **kw):
        channel = f"simdrive-{uuid.uuid4().hex[:8]}"
        self.network = canopen.Network(can.Bus(interface="virtual", channel=channel))
        self.spy = can.Bus(interface="virtual", channel=channel)
        self.drive = SimDrive(profile.joints[joint], joint, self.network, str(profile.drive_eds), **kw)
        self.node = self.drive.node

    def frames(self):
        out = []
        while (msg := self.spy.recv(0)) is not None:
            out.append(msg)
        return out

    def emcy_codes(self):
        return [int.from_bytes(m.data[:2], "little") for m in self.frames() if m.arbitration_id == 0x80 + self.node.id]

    def enable(self):
        self.drive.mode = cia402.CST
        for cw in (cia402.CW_SHUTDOWN, cia402.CW_SWITCH_ON, cia402.CW_ENABLE_OPERATION):
            self.drive.apply_controlword(cw)
        self.drive.target = 500
        assert self.drive.state == cia402.ENABLED

    def syncs(self, n):
        states = []
        for _ in range(n):
            self.drive.latch_rpdo(T)
            states.append(self.drive.state)
        return states

    def close(self):
        self.network.bus.shutdown()
        self.spy.shutdown()


@pytest.fixture
def rig(profile):
    r = Rig(profile)
    yield r
    r.close()


def test_quick_stop_active_lasts_its_ramp_then_switch_on_disabled(rig):
    """Old: QUICK STOP ACTIVE was turned into SWITCH ON DISABLED at the same SYNC (zero cycles)."""
    rig.enable()
    rig.drive.apply_controlword(cia402.CW_QUICK_STOP)
    assert rig.drive.state == cia402.QUICK_STOP and not rig.drive.braked()
    assert not rig.drive.statusword() & cia402.SW_TARGET_REACHED
    assert rig.drive.torque_nm() == 0.0                          # the torque slope (steep by default)
    states = rig.syncs(40)
    n = int(round(rig.drive.ramp_s / T))
    assert states[:n - 1] == [cia402.QUICK_STOP] * (n - 1)       # the ramp runs, whatever is commanded
    assert states[n - 1:] == [cia402.SWITCH_ON_DISABLED] * (41 - n) and rig.drive.braked()


def test_quick_stop_option_6_stays_with_standstill_and_allows_transition_16(rig):
    rig.drive._on_write(cia402.QUICK_STOP_OPTION, 0, None, (6).to_bytes(2, "little"))
    rig.enable()
    rig.drive.apply_controlword(cia402.CW_QUICK_STOP)
    assert set(rig.syncs(40)) == {cia402.QUICK_STOP}
    assert rig.drive.statusword() & cia402.SW_TARGET_REACHED and rig.drive.braked()
    rig.drive.apply_controlword(cia402.CW_ENABLE_OPERATION)      # CiA 402 transition 16
    assert rig.drive.state == cia402.ENABLED


def test_fault_reaction_lasts_its_ramp_and_fills_the_error_objects(rig):
    """Old: FAULT REACTION ACTIVE skipped; 0x1001 and 0x603F read 0 during a fault; no error-reset EMCY."""
    rig.enable()
    rig.frames()
    rig.drive.fault(0x2310)
    assert rig.drive.state == cia402.FAULT_REACTION and cia402.is_fault(rig.drive.statusword())
    states = rig.syncs(40)
    n = int(round(rig.drive.ramp_s / T))
    assert states[:n - 1] == [cia402.FAULT_REACTION] * (n - 1) and states[-1] == cia402.FAULT
    assert rig.node.sdo[cia402.ERROR_CODE].raw == 0x2310 and rig.node.sdo[cia402.ERROR_REGISTER].raw & 0x01
    assert rig.emcy_codes() == [0x2310]
    rig.drive.apply_controlword(cia402.CW_DISABLE_VOLTAGE)
    rig.drive.apply_controlword(cia402.CW_FAULT_RESET)
    assert rig.drive.state == cia402.SWITCH_ON_DISABLED
    assert rig.node.sdo[cia402.ERROR_CODE].raw == 0 and rig.node.sdo[cia402.ERROR_REGISTER].raw == 0
    assert rig.emcy_codes() == [0x0000]                            # error reset


@pytest.mark.parametrize("option, state", [(0, cia402.ENABLED), (1, cia402.FAULT_REACTION),
                                           (2, cia402.SWITCH_ON_DISABLED), (3, cia402.QUICK_STOP)])
def test_lost_master_heartbeat_sends_emcy_8130_and_applies_0x6007(rig, option, state):
    """Old: every lost master became FAULT (0x6007 ignored) and a drive in SWITCH ON DISABLED ignored it."""
    rig.drive._on_write(cia402.ABORT_CONNECTION_OPTION, 0, None, option.to_bytes(2, "little"))
    rig.enable()
    rig.frames()
    rig.drive.lost_master()
    rig.drive.lost_master()                                        # one EMCY per loss, not per check
    assert rig.drive.state == state and rig.emcy_codes() == [EMCY_HEARTBEAT]
    # also before the drive was enabled: the EMCY the master's start-up pause used to cause
    other = Rig(load_profile(DEFAULT_PROFILE, real_bus=False), joint=1)
    try:
        other.drive.lost_master()
        assert other.emcy_codes() == [EMCY_HEARTBEAT]
    finally:
        other.close()


def test_consumer_heartbeat_names_its_producer(rig):
    rig.drive._on_write(cia402.CONSUMER_HEARTBEAT, 1, None, ((126 << 16) | 50).to_bytes(4, "little"))
    assert (rig.drive.producer_id, rig.drive.consumer_timeout_ms) == (126, 50)


def _operational(rig):
    rig.node.tpdo.read()
    rig.node.rpdo.read()
    rig.drive.ready = True
    rig.node.nmt.state = "OPERATIONAL"


def _rpdo(rig, data):
    rp = rig.node.rpdo[1]
    rp.data, rp.is_received = bytearray(data), True


def test_short_rpdo_is_answered_with_emcy_8210_not_an_exception(rig):
    """Old: a 2-byte RPDO raised inside the SYNC handler (no TPDOs, no plant step for any drive)."""
    _operational(rig)
    rig.enable()
    rig.frames()
    _rpdo(rig, b"\x0f\x00")
    rig.drive.latch_rpdo(T)                                       # must not raise
    assert rig.emcy_codes() == [EMCY_PDO_LENGTH] and rig.drive.state == cia402.ENABLED


def test_rpdos_count_only_in_nmt_operational(rig):
    """Old: PDOs were accepted in PRE-OPERATIONAL and STOPPED."""
    _operational(rig)
    rig.drive.mode = cia402.CST
    for nmt in ("PRE-OPERATIONAL", "STOPPED"):
        rig.node.nmt.state = nmt
        _rpdo(rig, cia402.RPDO1.pack(cia402.CW_SHUTDOWN, 100))
        rig.drive.latch_rpdo(T)
        assert rig.drive.state == cia402.SWITCH_ON_DISABLED and rig.drive.target == 0
    rig.node.nmt.state = "OPERATIONAL"
    _rpdo(rig, cia402.RPDO1.pack(cia402.CW_SHUTDOWN, 100))
    rig.drive.latch_rpdo(T)
    assert rig.drive.state == cia402.READY and rig.drive.target == 100


def test_nmt_stopped_disables_the_drive(rig):
    rig.enable()
    rig.drive.on_nmt_stopped()
    assert rig.drive.state == cia402.SWITCH_ON_DISABLED and rig.drive.torque_nm() == 0.0


def test_resets_restore_the_defaults(rig):
    """Old: RESET COMMUNICATION / RESET NODE reset nothing (still enabled, 0x1017 kept)."""
    rig.node.sdo[cia402.PRODUCER_HEARTBEAT].raw = 10
    rig.enable()
    rig.drive.reset_application()
    assert rig.drive.state == cia402.SWITCH_ON_DISABLED and rig.drive.mode == 0 and rig.drive.target == 0
    assert rig.node.sdo[cia402.PRODUCER_HEARTBEAT].raw == rig.node.object_dictionary[cia402.PRODUCER_HEARTBEAT].default


def test_tpdo_transmission_type_disabled_bit_and_cob_id_are_obeyed(rig):
    """Old: TPDOs went out every SYNC whatever the transmission type, also when disabled (bit 31)."""
    _operational(rig)
    assert [c for c, _ in rig.drive.tpdo_frames(1)] == [0x181, 0x281]
    t1, t2 = rig.node.tpdo[1], rig.node.tpdo[2]
    t1.trans_type, t2.enabled = 4, False
    assert [c for c, _ in rig.drive.tpdo_frames(3)] == []
    assert [c for c, _ in rig.drive.tpdo_frames(8)] == [0x181]
    t1.trans_type, t1.cob_id = 255, 0x1C1                          # event-driven: not on SYNC
    assert rig.drive.tpdo_frames(8) == []
    t1.trans_type = 1
    assert [c for c, _ in rig.drive.tpdo_frames(8)] == [0x1C1]


def test_target_torque_and_rated_torque_written_by_sdo_apply(rig):
    """Old: 0x6071 written by SDO read back but was not applied; 0x6076 refused writes."""
    rig.enable()
    rig.node.sdo[cia402.TARGET_TORQUE].raw = -250
    assert rig.drive.torque_nm() == pytest.approx(-0.25 * rig.drive.rated_nm)
    rig.node.sdo[cia402.MOTOR_RATED_TORQUE].raw = 400
    assert rig.drive.rated_mnm == 400 and rig.node.sdo[cia402.MOTOR_RATED_TORQUE].raw == 400


def test_velocity_unit_objects_follow_the_profile(profile):
    prof_joint = dataclasses.replace(profile.joints[0], velocity_unit="mrpm", velocity_side="motor")
    r = Rig(dataclasses.replace(profile, joints=(prof_joint,) + profile.joints[1:]))
    try:
        assert r.node.sdo[cia402.SI_UNIT_VELOCITY].raw == 0xFDB44700
        assert r.node.sdo[cia402.GEAR_RATIO][1].raw / r.node.sdo[cia402.GEAR_RATIO][2].raw == prof_joint.gear_ratio
    finally:
        r.close()
