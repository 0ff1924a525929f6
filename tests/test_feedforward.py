"""The drives' feed-forward (``residuals.drive_feedforward_basis``): the simulated drives follow the
measured angles, with the torque they applied rebuilt from the torque sensors.

The sensors lag (``offset.torque_s``, 2 ms in the bundled data) and are noisy (0.05 N*m).  Built from
the torque as measured, the simulated torque lagged with it and echoed its noise: at the truth of the
bundled cohort the torque chi^2 was smallest at delays 1.0 ms short of the generator's, and the fitted
delays were 1.3 ms short in all 18 trials (fit/README.md, "Feed-forward torque").  The basis now carries
the torque's rate with the fitted delay as its coefficient, and the torque goes through a zero-phase
low-pass first (``feedforward_torque_lowpass_hz``).
"""

import dataclasses

import numpy as np
import pytest
from test_sensor_errors import BUNDLED, TRUTH, at_truth, dataset_at_truth

from coexos_id.identify import residuals
from coexos_id.physics.forces import default_sim_config

AS_MEASURED = {"feedforward_torque_delay": False, "feedforward_torque_lowpass_hz": 0.0}   # sessions 1-15


def loop_torque(E, Ed, coef, cfg):
    """The PD torque ``kp e + kd e'`` of the tracking error ``sum_k coef_k E_k``."""
    e = np.einsum("kj,ktj->tj", coef, E)
    ed = np.einsum("kj,ktj->tj", coef, Ed)
    return np.asarray(cfg.kp_nm_per_rad) * e + np.asarray(cfg.kd_nm_s_per_rad) * ed, e, ed


def test_feedforward_reference_inverts_the_drive_loop():
    """With the feed-forward, the PD loop of the simulated drives produces exactly the torque the motion
    needed; from a torque sensor that lags by tau, the rate term brings back the torque of now."""
    cfg = default_sim_config()
    dt, n, tau = 0.002, 1500, 0.004
    t = np.arange(n) * dt
    q = np.stack([np.sin(2 * t + j) for j in range(5)], 1)
    qd, qdd = np.gradient(q, dt, axis=0), np.gradient(np.gradient(q, dt, axis=0), dt, axis=0)
    torque = lambda s: 3.0 * np.cos(3 * s)[:, None] * np.arange(1, 6)
    rate = lambda s: -9.0 * np.sin(3 * s)[:, None] * np.arange(1, 6)
    arm = np.full(5, 0.5)
    visc, coul, strib = np.full(5, 2.0), np.full(5, 1.5), np.full(5, 0.4)
    th = np.tanh(qd / float(cfg.drive_w_eps_rad_s))
    needed = (torque(t) + visc * qd + arm * qdd
              + (coul + strib * np.exp(-(qd / float(cfg.drive_w_stribeck_rad_s)) ** 2)) * th)

    E, Ed = residuals.drive_feedforward_basis(q, qd, qdd, torque(t), arm, cfg, dt)
    assert np.all(E[4] == 0.0) and np.all(Ed[4] == 0.0)                 # no rate given: no rate term
    pd, e, ed = loop_torque(E, Ed, np.stack([np.ones(5), visc, coul, strib, np.zeros(5)]), cfg)
    np.testing.assert_allclose(pd, needed, atol=1e-9)
    assert np.allclose(np.diff(e, axis=0) / dt, ed[1:], atol=1e-9)     # e' is the derivative of e
    assert np.max(np.abs(e)) > 1e-4                                      # a real lag: > 0.1 mrad

    lagged = torque(t - tau)                                             # what a sensor lagging by tau reads
    E, Ed = residuals.drive_feedforward_basis(q, qd, qdd, lagged, arm, cfg, dt, rate(t - tau))
    coef = np.stack([np.ones(5), visc, coul, strib, np.full(5, tau)])
    with_rate = np.abs(loop_torque(E, Ed, coef, cfg)[0] - needed).max()
    without = np.abs(loop_torque(E, Ed, coef * np.array([1, 1, 1, 1, 0])[:, None], cfg)[0] - needed).max()
    assert without > 0.15                                                # 15 N*m/s x 4 ms: 0.18 N*m
    assert with_rate < 0.02 * without                                    # second order in tau: 2e-3 N*m


def test_drive_reference_takes_the_trials_torque_delay():
    """``TrialPrelude.reference`` reads the trial's fitted torque delay as the rate term's coefficient."""
    cfg = default_sim_config()
    dt, n = 0.002, 400
    t = np.arange(n) * dt
    q = np.stack([np.sin(2 * t + j) for j in range(5)], 1)
    qd = np.gradient(q, dt, axis=0)
    torque = 3.0 * np.cos(3 * t)[:, None] * np.ones(5)
    E, Ed = residuals.drive_feedforward_basis(q, qd, np.gradient(qd, dt, axis=0), torque, np.full(5, 0.1), cfg, dt,
                                              np.gradient(torque, dt, axis=0))
    from coexos_id.model import params
    p = params.default_params()
    trial = residuals.TrialData(None, q, qd, t, None, None, None, None, p, E, Ed)
    q0, _ = residuals.drive_reference(trial, p, 0.0, np)
    q2, _ = residuals.drive_reference(trial, p, 0.002, np)
    np.testing.assert_allclose(q2 - q0, 0.002 * E[4], atol=1e-15)
    assert np.abs(q2 - q0).max() > 1e-7


@pytest.fixture(scope="module")
def p01_at_truth():
    return dataset_at_truth(BUNDLED, TRUTH, "P01")


def torque_chi2_by_delay_shift(trials, truth, shifts_ms, **kw):
    """The torque channels' chi^2 at the truth with every trial's torque delay shifted by ``shifts_ms``."""
    pb, _, chi = at_truth(trials, truth, **kw)
    delays = [j for j, lab in enumerate(pb.layout.labels()) if lab.endswith("offset.torque_s")]
    x0 = np.asarray(residuals.to_physical(pb.u0, pb.lo, pb.hi))
    m = pb.batch.t_meas.shape[1]
    out = []
    for s in shifts_ms:
        x = x0.copy()
        x[delays] += s * 1e-3
        r_t = pb.evaluate(np.asarray(residuals.to_unconstrained(x, pb.lo, pb.hi)))[2]
        out.append(float(np.sum(r_t[:, 3 * m:] ** 2)))
    return np.array(out), chi


def test_at_the_truth_the_torque_fits_best_at_the_generators_delays(p01_at_truth):
    """The bundled P01 (six trials) at the truth: the torque chi^2 is smallest at the generator's torque
    delays, and the torque residuals are at the sensors' noise (mean square 1.007, against 0.914 with the
    feed-forward of the torque as measured).  Before: smallest 1.0 ms short (the bias of the fitted
    delays), the noise echoed."""
    trials, truth, _ = p01_at_truth
    shifts = (-1.0, -0.5, 0.0, 0.5)
    chi2, chi = torque_chi2_by_delay_shift(trials, truth, shifts)
    print("recipe", dict(zip(shifts, np.round(chi2 - chi2.min(), 1))), chi["mean_square"])
    assert shifts[int(np.argmin(chi2))] == 0.0, chi2 - chi2.min()
    assert abs(chi["mean_square"]["T"] - 1.0) < 0.03, chi
    old, chi_old = torque_chi2_by_delay_shift(trials, truth, shifts, **AS_MEASURED)
    print("as measured", dict(zip(shifts, np.round(old - old.min(), 1))), chi_old["mean_square"])
    assert shifts[int(np.argmin(old))] < 0.0                              # the bias this fixes
    assert chi_old["mean_square"]["T"] < chi["mean_square"]["T"] - 0.05    # ... and the echoed noise


def test_the_lowpass_is_zero_phase_and_keeps_slow_torque():
    """``prepare.lowpass``: a 1 Hz torque passes unchanged and undelayed, 50 Hz noise does not."""
    from coexos_id.identify import prepare
    dt = 0.0005
    t = np.arange(20000) * dt
    slow = np.sin(2 * np.pi * t)[:, None]
    fast = 0.1 * np.sin(2 * np.pi * 50 * t)[:, None]
    out = prepare.lowpass(slow + fast, 20.0, dt)
    inner = slice(2000, -2000)
    np.testing.assert_allclose(out[inner], slow[inner], atol=3e-3)
    assert np.std((out - slow)[inner]) < 0.05 * np.std(fast)             # |H(50 Hz)| = 0.025


def test_a_trials_residuals_do_not_depend_on_the_longer_trials_beside_it(p01_at_truth):
    """P01's Experiment I cut to 6.5 s, fitted alone and in one batch with the full (8.25 s) Experiment II:
    padded to the longer trial, its residuals are the same to 1e-6 sigma.  Until session 17 the padding's
    feed-forward was zero -- no tracking error, so the simulated drives let the arm's load go -- and the
    last sample fell into it: T2 was ~100 sigma off there (every shorter trial of a designed session)."""
    trials, truth, _ = p01_at_truth
    one, two = (next(t for t in trials if t.trial_id == f"P01_{s}") for s in ("I_p90", "II_p90"))
    keep = np.asarray(one.columns["time_s"]) <= np.asarray(one.columns["time_s"])[0] + 6.5 + 1e-9
    short = dataclasses.replace(one, columns={k: np.asarray(v)[keep] for k, v in one.columns.items()})
    alone = at_truth([short], truth)[0]
    beside = at_truth([short, two], truth)[0]
    m = alone.batch.t_meas.shape[1]
    assert beside.batch.t_meas.shape[1] > m and beside.batch.q_ref.shape[1] > alone.batch.q_ref.shape[1]
    r_alone = alone.evaluate(alone.u0)[2][0]
    r_beside = beside.evaluate(beside.u0)[2][0]
    M = beside.batch.t_meas.shape[1]
    ours = np.concatenate([np.arange(3 * m), 3 * M + np.arange(5 * m)])        # its own samples in the padded rows
    np.testing.assert_allclose(r_beside[ours], r_alone, rtol=0, atol=1e-6)
    assert np.all(r_beside[3 * m:3 * M] == 0) and np.all(r_beside[3 * M + 5 * m:] == 0)   # padding carries no weight
