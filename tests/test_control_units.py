"""Issue 22, findings 2 and 4: the drives' units and the torque-sensor source come from the profile
(per joint), are checked against the drive's own objects at start-up, and the loop -- limits,
damping, the rest check -- sees SI values whatever the drive reports in.  Lock-step: deterministic."""

import dataclasses
import time

import can
import numpy as np
import pytest

from coexos_id.control import cia402
from coexos_id.control.bus import Master, MasterError
from coexos_id.control.loop import Phase
from coexos_id.control.profile import DEFAULT_PROFILE, ProfileError, load_profile
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.control.sim.drives import SimDrive, sample_all
from coexos_id.control.sim.vbus import QuickVirtualBus
from coexos_id.experiments import protocol


@pytest.fixture(scope="module")
def fast():
    p = load_profile(DEFAULT_PROFILE, real_bus=False)
    return dataclasses.replace(p, safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1))


def _with_joint(profile, name, **kw):
    joints = tuple(dataclasses.replace(j, **kw) if j.name == name else j for j in profile.joints)
    return dataclasses.replace(profile, joints=joints)


def _session(tmp_path, profile, name="s", mode="transparent", duration_s=0.3):
    cfg = SessionConfig(params_path=None, mode=mode, profile_path=profile, sim=True, realtime=False,
                        spec=protocol.experiment("IV", plane_deg=90.0), duration_s=duration_s, out_dir=tmp_path / name,
                        participant="active")
    return run_session(cfg)


def test_motor_side_rpm_velocity_is_scaled_by_the_profile(tmp_path, fast):
    """Old code: 0x606C was decoded as output counts/s whatever the drive reports (and the profile
    had no key for it)."""
    prof = _with_joint(_with_joint(fast, "R2", velocity_unit="mrpm", velocity_side="motor"),
                       "R3", velocity_unit="rpm", velocity_side="output")
    res = _session(tmp_path, prof, mode="passive", duration_s=1.0)
    assert res.summary["safety_events"] == [] and res.run.enabled_cycle is not None
    w_loop = res.run.columns("w", "_rad_s")
    w_true = res.device.arrays()["w"]
    k = res.run.column("cycle").astype(int)
    # the loop's velocity of cycle k is the plant's at device SYNC k (sampled, then rounded to the unit)
    ok = k < len(w_true)
    j = prof.joints
    tol = np.array([abs(x.rad_s_per_velocity_unit) for x in j])
    assert (np.abs(w_loop[ok] - w_true[k[ok]]) <= 0.5 * tol + 1e-12).all()
    # on the wire: R2 in 0.001 rpm of the motor (x gear), R3 in rpm of the output
    sample_all(res.device.drives, np.zeros(5), np.full(5, 0.5), np.zeros(5))
    raw = [d.velocity for d in res.device.drives]
    assert raw[1] == round(0.5 * 60_000 * j[1].gear_ratio / (2 * np.pi)) and raw[2] == round(0.5 * 60 / (2 * np.pi))
    assert (np.abs(np.array(raw) * [x.rad_s_per_velocity_unit for x in j] - 0.5) <= tol / 2 + 1e-12).all()
    assert j[1].rad_s_per_velocity_unit == pytest.approx(2 * np.pi / (60_000 * j[1].gear_ratio))


def test_profile_refuses_a_motor_side_count_velocity_and_unknown_units(tmp_path):
    text = DEFAULT_PROFILE.read_text().replace("node_id = 2\n", "node_id = 2\nvelocity_side = \"motor\"\n", 1)
    text = text.replace("node_id = 3\n", "node_id = 3\nvelocity_unit = \"rad\"\n", 1)
    text = text.replace("node_id = 4\n", "node_id = 4\ntorque_sensor = \"analog_input\"\n", 1)
    for name in ("cia402_drive.eds", "cia401_drawwire.eds"):
        (tmp_path / name).write_text((DEFAULT_PROFILE.parent / name).read_text())
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(ProfileError) as e:
        load_profile(tmp_path / "p.toml", real_bus=False)
    msg = str(e.value)
    assert "[joints.R2] velocity_unit = 'counts_s' counts the output encoder" in msg
    assert "[joints.R3] velocity_unit = 'rad'" in msg
    assert "[joints.R4] torque_sensor = 'analog_input' needs torque_sensor_nm_per_count" in msg
    assert "\n" not in msg


def test_start_up_refuses_a_drive_whose_velocity_unit_differs(tmp_path, fast, monkeypatch):
    """0x60A9 says rpm, the profile says output counts/s: refused before anything is enabled."""
    real = SimDrive._on_read

    def on_read(self, index, subindex, od):
        if index == cia402.SI_UNIT_VELOCITY and self.joint.name == "R4":
            return cia402.SI_VELOCITY_OF["rpm"]
        return real(self, index, subindex, od)
    monkeypatch.setattr(SimDrive, "_on_read", on_read)
    with pytest.raises(MasterError, match=r"R4 \(node 4\): velocity unit 0x60A9 = 0x00B44700 but the profile says "
                                          r"velocity_unit = 'counts_s'.*\[joints.R4\]"):
        _session(tmp_path, fast)
    # and the gear ratio (0x6091) where the velocity is motor side
    assert cia402.units_mismatch(dataclasses.replace(fast.joints[1], velocity_unit="rpm", velocity_side="motor"),
                                 cia402.SI_VELOCITY_OF["rpm"], (100, 1)) .startswith("gear ratio 0x6091 = 100/1")


def test_rest_check_reads_the_configured_analog_input_torque_sensor(tmp_path, fast):
    """Old code: the torque sensor was always 0x6077 in per mille of rated torque.  Here R2's sensor
    is wired to the drive's analog input 0x2401 at 0.005 N*m per count: the master maps that object
    into TPDO1, and the rest check (and the log) read it in that scale."""
    prof = _with_joint(fast, "R2", torque_sensor="analog_input", torque_sensor_index=0x2401,
                       torque_sensor_nm_per_count=0.005)
    res = _session(tmp_path, prof)
    assert res.summary["safety_events"] == [] and res.run.enabled_cycle is not None   # rest check passed
    d = res.device.drives[1]
    assert [(v.index, v.subindex, v.length) for v in d.node.tpdo[1].map] == [(0x6041, 0, 16), (0x2401, 0, 16)]
    rest = res.run.column("phase") == Phase.REST
    k = res.run.column("cycle").astype(int)[rest]
    sensor_true = res.device.arrays()["sensor"][k, 1]
    np.testing.assert_allclose(res.run.columns("sensor", "_nm")[rest, 1], sensor_true, atol=0.0026)
    assert np.abs(sensor_true).max() > 0.04       # a real load at rest, which a wrong scale would misread


def test_torque_sensor_of_a_separate_node_is_read_from_its_pdo(tmp_path, fast):
    prof = _with_joint(_with_joint(fast, "R1", torque_sensor="node", torque_sensor_cob_id=0x1A0,
                                   torque_sensor_nm_per_count=0.01, torque_sensor_byte=2),
                       "R2", torque_sensor="node", torque_sensor_cob_id=0x1A0, torque_sensor_nm_per_count=0.01)
    channel = f"sensor-{tmp_path.name}"
    master = Master(prof, QuickVirtualBus(channel))
    master.connect()
    other = QuickVirtualBus(channel)
    try:
        other.send(can.Message(arbitration_id=0x1A0, data=(-250).to_bytes(2, "little", signed=True)
                               + (1234).to_bytes(2, "little", signed=True), is_extended_id=False))
        for _ in range(200):                      # bounded by polls, not by a latency
            if master.snapshot().torque_permille[0] != 0:
                break
            time.sleep(0.01)
        raw = master.snapshot().torque_permille
        assert raw[0] == 1234 and raw[1] == -250
        assert prof.joints[0].sensor_nm_per_count * raw[0] == pytest.approx(12.34)
    finally:
        master.network.disconnect()
        other.shutdown()


def test_bus_log_import_refuses_a_separate_torque_sensor_node(tmp_path, fast):
    from coexos_id.control.canlog import CanLogError, import_can_log
    prof = _with_joint(fast, "R1", torque_sensor="node", torque_sensor_cob_id=0x1A0, torque_sensor_nm_per_count=0.01)
    with pytest.raises(CanLogError, match=r"R1 read their torque sensor from a separate node's PDO"):
        import_can_log(tmp_path / "none.blf", prof, messages=[])
