"""The safety layer as pure logic: each behaviour, with synthetic feedback (no bus)."""

import numpy as np
import pytest

from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.safety import (
    EStopInput,
    Fault,
    HeartbeatWatchdog,
    SafetyLayer,
    rest_mismatch,
)

OK_SW = np.full(5, 0x0227)       # operation enabled, remote


@pytest.fixture(scope="module")
def profile():
    return load_profile(DEFAULT_PROFILE)


def fresh(n=5):
    return np.zeros(n, dtype=int)


def test_torque_is_clamped_per_joint(profile):
    s = SafetyLayer(profile)
    big = np.array([100.0, -100.0, 100.0, -100.0, 100.0])
    for _ in range(2000):                                # past the slew limit
        out = s.limit(big)
    np.testing.assert_allclose(out, np.sign(big) * profile.array("torque_limit_nm"))
    assert (s.saturated_cycles > 0).all()


def test_slew_rate_limits_a_step(profile):
    s = SafetyLayer(profile)
    step = np.array([0.0, 20.0, 0.0, 0.0, 0.0])
    per_cycle = profile.joints[1].slew_limit_nm_per_s * profile.bus.period_s
    outs = np.array([s.limit(step)[1] for _ in range(40)])
    np.testing.assert_allclose(np.diff(outs[:20]), per_cycle, rtol=1e-12)      # ramps at the limit ...
    assert outs[0] == pytest.approx(per_cycle) and outs[-1] == pytest.approx(20.0)   # ... then holds the command


def test_non_finite_command_becomes_zero(profile):
    s = SafetyLayer(profile)
    out = s.limit([np.nan, np.inf, 1.0, 0.0, 0.0])
    assert np.isfinite(out).all() and out[0] == 0 and out[1] == 0


@pytest.mark.parametrize("kind", ["velocity", "position", "stale", "drive_fault"])
def test_feedback_faults_latch_zero_torque_until_explicit_reset(profile, kind):
    s = SafetyLayer(profile)
    q, w, age, sw = np.full(5, 0.3), np.zeros(5), fresh(), OK_SW.copy()
    s.check_feedback(0, q, w, age, sw)
    assert not s.faulted and np.abs(s.limit(np.ones(5))).sum() > 0
    if kind == "velocity":
        w = w.copy(); w[2] = 1.01 * profile.joints[2].velocity_limit_rad_s
    elif kind == "position":
        q = q.copy(); q[1] = profile.joints[1].position_max_rad + 1e-3
    elif kind == "stale":
        age = age.copy(); age[4] = profile.safety.stale_feedback_cycles + 1
    else:
        sw = sw.copy(); sw[3] = 0x0208
    s.check_feedback(1, q, w, age, sw)
    assert s.faulted and s.active[0].fault.name.lower().startswith(kind.split("_")[0][:5])
    # latched: normal feedback again, still zero torque
    for k in range(2, 20):
        s.check_feedback(k, np.full(5, 0.3), np.zeros(5), fresh(), OK_SW)
        assert (s.limit(np.full(5, 3.0)) == 0).all()
    assert not s.reset(causes_cleared=False) and s.faulted
    assert s.reset(causes_cleared=True) and not s.faulted
    assert s.gain(100) == 0.0                             # after a reset the soft start must run again


def test_boundary_values_are_not_faults(profile):
    s = SafetyLayer(profile)
    j = profile.joints[1]
    q = np.full(5, 0.3); q[1] = j.position_max_rad
    w = np.zeros(5); w[1] = j.velocity_limit_rad_s
    age = fresh(); age[:] = profile.safety.stale_feedback_cycles
    s.check_feedback(0, q, w, age, OK_SW)
    assert not s.faulted


def test_encoder_spike_between_fresh_samples_only(profile):
    s = SafetyLayer(profile)
    q = np.full(5, 0.3)
    s.check_feedback(0, q, np.zeros(5), fresh(), OK_SW)
    stale = fresh(); stale[1] = 1
    q2 = q.copy(); q2[1] += 0.2
    s.check_feedback(1, q2, np.zeros(5), stale, OK_SW)   # not fresh: no verdict
    assert not s.faulted
    s.check_feedback(2, q2, np.zeros(5), fresh(), OK_SW)  # previous not fresh: no verdict
    assert not s.faulted
    q3 = q2.copy(); q3[1] += 0.2
    s.check_feedback(3, q3, np.zeros(5), fresh(), OK_SW)
    assert s.faulted and s.active[0].fault is Fault.SPIKE and s.active[0].joint == "R2"


def test_possible_motion_is_not_a_spike(profile):
    s = SafetyLayer(profile)
    dt, v = profile.bus.period_s, profile.joints[1].velocity_limit_rad_s
    q = np.full(5, 0.3)
    for k in range(10):
        q = q + np.array([0, 0.9 * v * dt, 0, 0, 0])
        s.check_feedback(k, q, np.zeros(5), fresh(), OK_SW)
    assert not s.faulted


def test_status_check_can_be_suspended_during_a_fault_reset(profile):
    s = SafetyLayer(profile)
    s.check_feedback(0, np.full(5, 0.3), np.zeros(5), fresh(), np.full(5, 0x0208), check_status=False)
    assert not s.faulted


def test_soft_start_ramps_the_gain_and_a_fault_zeroes_it(profile):
    s = SafetyLayer(profile)
    n = int(round(profile.safety.soft_start_s / profile.bus.period_s))
    assert s.gain(5) == 0.0                   # no ramp before enabling
    s.start_ramp(10)
    assert s.gain(10) == 0.0 and s.gain(10 + n // 2) == pytest.approx(0.5, abs=1e-3) and s.gain(10 + n) == 1.0
    s.trip(Fault.EMCY, 10 + n, "test")
    assert s.gain(10 + n + 1) == 0.0


def test_consecutive_overruns_are_a_fault(profile):
    s = SafetyLayer(profile)
    lim = profile.safety.stale_feedback_cycles
    for k in range(lim):
        s.check_timing(k, True)
    s.check_timing(lim, False)                # one good cycle resets the count
    for k in range(lim):
        s.check_timing(lim + 1 + k, True)
    assert not s.faulted
    s.check_timing(2 * lim + 2, True)
    assert s.faulted and s.active[0].fault is Fault.OVERRUN


def test_rest_check_passes_within_tolerance_and_names_the_joint_otherwise(profile):
    model = np.array([0.0, 10.0, 0.0, 2.0, 0.0])
    tol = profile.safety.rest_tolerance_nm + profile.safety.rest_tolerance_fraction * 10.0
    samples = np.tile(model, (50, 1)) + 0.05 * np.random.default_rng(0).standard_normal((50, 5))
    assert rest_mismatch(profile, np.zeros(5), np.zeros((50, 5)), samples, model) == []
    off = samples.copy(); off[:, 1] += 1.05 * tol
    problems = rest_mismatch(profile, np.zeros(5), np.zeros((50, 5)), off, model)
    assert len(problems) == 1 and problems[0].startswith("R2: torque sensor reads")
    moving = np.zeros((50, 5)); moving[10, 3] = 2 * profile.safety.rest_velocity_rad_s
    assert rest_mismatch(profile, np.zeros(5), moving, samples, model)[0].startswith("R4 is not at rest")


def test_heartbeat_watchdog_detects_silence_and_wrong_state():
    wd = HeartbeatWatchdog(3, timeout_s=0.035)
    wd.arm(0.0)                              # never heard: counts from arming
    assert wd.check(0.03) == []
    assert [i for i, _ in wd.check(0.04)] == [0, 1, 2]
    for i in range(3):
        wd.beat(i, 0x05, 0.04)
    assert wd.check(0.07) == []
    for i in (0, 2):
        wd.beat(i, 0x05, 0.07)
    wd.beat(1, 0x7F, 0.07)                   # went pre-operational
    probs = wd.check(0.08)
    assert [i for i, _ in probs] == [1] and "NMT state 0x7F" in probs[0][1]
    wd.beat(1, 0x05, 0.09)
    probs = wd.check(0.07 + 0.036)
    assert [i for i, _ in probs] == [0, 2] and "silent" in probs[0][1]


def test_estop_by_button_frame_and_by_silence():
    e = EStopInput(timeout_s=0.05, required=True)
    e.arm(0.0)
    e.on_frame(b"\x00", 0.01)
    assert e.check(0.05) is None
    assert "silent" in e.check(0.07)           # the node stopped: fail safe
    e2 = EStopInput(timeout_s=0.05, required=True)
    e2.on_frame(b"\x01", 0.0)
    assert "pressed" in e2.check(0.001)
    e3 = EStopInput()
    e3.press("operator")
    assert e3.check(10.0) == "operator"
