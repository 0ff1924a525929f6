"""Device profile (strict TOML), bus schedule, the CiA 402 state machine helpers and unit conversions."""

import dataclasses

import canopen
import numpy as np
import pytest

from coexos_id.control import cia402
from coexos_id.control.profile import (
    DEFAULT_PROFILE,
    ProfileError,
    check_schedule,
    frame_bits,
    load_profile,
    schedule_us,
)
from coexos_id.model import names


@pytest.fixture(scope="module")
def profile():
    return load_profile(DEFAULT_PROFILE)


def _edited(tmp_path, old, new, count=1):
    text = DEFAULT_PROFILE.read_text()
    assert old in text, old
    out = tmp_path / "p.toml"
    out.write_text(text.replace(old, new, count))
    for f in ("cia402_drive.eds", "cia401_drawwire.eds"):
        (tmp_path / f).write_bytes((DEFAULT_PROFILE.parent / f).read_bytes())
    return out


def test_default_profile_loads_with_the_drives_torque_scaling(profile):
    assert [j.name for j in profile.joints] == list(names.ACTIVE_JOINTS)
    # R2: HD 1:120 (Table 3) and a 0.40 N*m motor: 1000 per mille = 48 N*m at the output
    assert profile.joints[1].rated_torque_nm == pytest.approx(48.0)
    assert (profile.array("torque_limit_nm") <= profile.rated_torque_nm).all()
    assert profile.bus.period_s == pytest.approx(1 / profile.bus.sync_hz)


@pytest.mark.parametrize("old, new, message", [
    ("torque_limit_nm = 35.0", "torque_limt_nm = 35.0", r"\[joints.R2\] unknown key 'torque_limt_nm'"),
    ("torque_limit_nm = 35.0", "torque_limit_nm = 80.0", r"torque_limit_nm = 80 exceeds the rated output torque 48"),
    ("position_max_rad = 2.40", "position_max_rad = 2.90", r"\[joints.R2\] position limits .* range \[0, 2.618\]"),
    ("node_id = 3", "node_id = 2", r"node_id = 2 is used by another joint"),
    ("heartbeat_timeout_ms = 35", "heartbeat_timeout_ms = 15", r"heartbeat_timeout_ms = 15 must exceed twice"),
    ("sync_hz = 500", 'sync_hz = "fast"', r"\[bus\] sync_hz = 'fast' must be a number"),
    ("soft_start_s = 2.0", "soft_start_s = -1.0", r"\[safety\] soft_start_s = -1.0 is outside"),
    ("[modes.resistance]", "[modes.sport]", r"unknown mode 'sport'"),
])
def test_bad_profiles_are_refused_naming_table_and_key(tmp_path, old, new, message):
    with pytest.raises(ProfileError, match=message):
        load_profile(_edited(tmp_path, old, new))


def test_every_problem_is_reported_at_once(tmp_path):
    path = _edited(tmp_path, "kp_nm_per_rad = 600.0", "kp_nm_per_rad = -5.0")
    text = path.read_text().replace("gear_ratio = 50.0", "gear_ratio = 0.1")
    path.write_text(text)
    with pytest.raises(ProfileError) as e:
        load_profile(path)
    assert "[joints.R3] kp_nm_per_rad = -5.0" in str(e.value) and "[joints.R4] gear_ratio = 0.1" in str(e.value)


def test_frame_length_matches_the_can_frame_format():
    # CAN 2.0A, 8 data bytes: 44 + 64 bits + 3 bits interframe space, without stuffing
    assert frame_bits(8, 0.0) == 111
    assert frame_bits(0, 0.0) == 47
    assert frame_bits(8, 0.2) == pytest.approx(111 + 0.2 * 98)


def test_bus_schedule_fits_at_500_hz_and_not_at_1_khz(profile):
    s = check_schedule(profile)
    assert s["total_us"] < s["period_us"] == pytest.approx(2000)
    # SYNC + 5 x (4-byte TPDO1 + 8-byte TPDO2 + 4-byte RPDO) + draw-wire ~ 1.5 ms of frames at 1 Mbit/s
    assert 1300 < s["total_us"] - s["compute_us"] < 1800
    fast = profile.with_sync_hz(1000)
    assert schedule_us(fast)["total_us"] > 1000
    with pytest.raises(ProfileError, match=r"sync_hz = 1000: one cycle needs .* use sync_hz <= \d+ or put the drives"):
        check_schedule(fast)


def test_eds_has_the_mapped_objects_pdo_mappable():
    od = canopen.import_od(str(DEFAULT_PROFILE.parent / "cia402_drive.eds"), 1)
    for mapping in cia402.RPDO_MAPPING + cia402.TPDO_MAPPING:
        for index, sub, bits in mapping:
            var = od[index]
            assert var.pdo_mappable and len(var) == bits, hex(index)
    assert od[cia402.DEVICE_TYPE].default & 0xFFFF == cia402.DEVICE_TYPE_DRIVE
    assert od[cia402.SUPPORTED_MODES].default & cia402.CST_SUPPORTED_BIT
    assert od[0x1400][1].default == 0x201          # $NODEID resolved


def test_statusword_decoding_of_every_state():
    for state, sw in cia402.STATUSWORD_OF.items():
        assert cia402.state_of(sw | 0x0200 | 0x0010 * (state in (cia402.READY,))) == state
    assert cia402.is_fault(0x0008) and cia402.is_fault(0x000F) and not cia402.is_fault(0x0027)


def test_controlwords_walk_a_drive_to_operation_enabled_and_never_reset_a_fault():
    state, path = cia402.SWITCH_ON_DISABLED, []
    for _ in range(5):
        state = cia402.drive_transition(state, cia402.controlword_towards(state))
        path.append(state)
    assert path[:3] == [cia402.READY, cia402.SWITCHED_ON, cia402.ENABLED] and path[-1] == cia402.ENABLED
    # a fault stays until the explicit fault-reset edge
    for _ in range(3):
        assert cia402.drive_transition(cia402.FAULT, cia402.controlword_towards(cia402.FAULT)) == cia402.FAULT
    assert cia402.drive_transition(cia402.FAULT, cia402.CW_FAULT_RESET, fault_reset_edge=True) == cia402.SWITCH_ON_DISABLED
    assert cia402.drive_transition(cia402.FAULT, cia402.CW_FAULT_RESET, True, fault_cause=True) == cia402.FAULT
    # quick stop from operation enabled; disable operation brakes (SWITCHED ON)
    assert cia402.drive_transition(cia402.ENABLED, cia402.CW_QUICK_STOP) == cia402.QUICK_STOP
    assert cia402.drive_transition(cia402.ENABLED, cia402.CW_SWITCH_ON) == cia402.SWITCHED_ON


def test_unit_conversions_round_trip(profile):
    j = profile.joints[1]
    q = np.array([-0.05, 0.3, 2.1])
    counts = cia402.rad_to_counts(q, j.encoder_counts_per_rev)
    np.testing.assert_allclose(cia402.counts_to_rad(counts, j.encoder_counts_per_rev), q, atol=2 * np.pi / 2**19)
    pm = cia402.torque_to_permille([12.0, -48.0, 100.0], j.rated_torque_nm)
    assert list(pm) == [250, -1000, 2083]
    np.testing.assert_allclose(cia402.permille_to_torque(pm[:2], j.rated_torque_nm), [12.0, -48.0])
    # a reversed encoder flips the sign, an offset shifts the zero
    assert cia402.counts_to_rad(1000 + 2**17, 2**19, -1, 1000) == pytest.approx(-np.pi / 2)


def test_feedback_wait_must_cover_the_tpdos_wire_time_and_the_drive_latency(profile):
    """Issue 22: at 500 Hz SYNC + every TPDO take 1,186 us of wire time; the old 60 % wait (1,200 us)
    left 14 us for the drives to answer."""
    s = check_schedule(profile)
    assert s["feedback_wait_us"] >= s["feedback_us"] > s["sync_us"] + s["tpdo_us"]
    short = dataclasses.replace(profile, bus=dataclasses.replace(profile.bus, feedback_wait_fraction=0.6))
    with pytest.raises(ProfileError, match=r"\[bus\] feedback_wait_fraction = 0.6 waits 1200 us .* 1186 us of wire time "
                                           r"plus 150 us of drive latency .* use feedback_wait_fraction >= 0.67"):
        check_schedule(short)
