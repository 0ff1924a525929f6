"""The sensors' own errors as nuisance parameters of the fit (``residuals.sensor_errors``).

A torque sensor reads ``T + offset`` and a draw-wire sensor ``gain * d`` (``experiments/sensors.py``:
0.15 N*m of bias per sensor and trial, three times the noise).  The fit profiles both out in closed
form; here: the closed form is the least-squares solution, the projected Jacobian gives the
intervals of the joint fit, the bundled dataset at its truth costs what its noise alone gives once
the offsets are profiled (and six times that without), the offsets found are the generator's biases,
and the chi-square check says which of noise, model error or overstated noise levels it sees.
"""

import dataclasses
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from coexos_id.data import cohort, datasets
from coexos_id.demo import BUNDLED, TRUTH, truth_of
from coexos_id.identify import problem, residuals, results
from coexos_id.identify.config import FitConfig
from coexos_id.model import params

NOISE_D, NOISE_T = 1e-4, 0.05          # the bundled sensors' white noise (experiments/sensors.py)


def fake_trial(rng, m=200, gain_precision=1e6, offsets=True):
    d_w = rng.uniform(0.5, 2.0, (m, 3)) * (rng.uniform(size=(m, 3)) > 0.1)
    t_w = rng.uniform(0.5, 2.0, (m, 5)) * (rng.uniform(size=(m, 5)) > 0.1)
    t_w[:, 4] = 0.0                                                    # a channel without weight
    zeros = np.zeros((1, 5))
    return residuals.TrialData(None, zeros, zeros, np.arange(m) * 0.01, rng.normal(0, 0.02, (m, 3)),
                               rng.normal(0, 1.0, (m, 5)), d_w, t_w, None,
                               sensor_model=np.array([1.0 if offsets else 0.0, gain_precision]))


def test_the_closed_form_is_the_least_squares_solution_in_numpy_and_jax():
    rng = np.random.default_rng(1)
    tr = fake_trial(rng)
    d_sim = tr.d_meas * 0.9 + rng.normal(0, 1e-3, tr.d_meas.shape)
    t_sim = tr.t2_meas - np.array([0.3, -0.1, 0.05, 0.0, 0.7]) + rng.normal(0, 0.1, tr.t2_meas.shape)
    gain, offset = residuals.sensor_errors(tr, d_sim, t_sim, np)
    lam = tr.sensor_model[1]
    for j in range(3):     # min sum w^2 (g d_sim - d_meas)^2 + lam (g - 1)^2 by lstsq on the stacked rows
        a = np.concatenate([tr.d_weight[:, j] * d_sim[:, j], [np.sqrt(lam)]])
        b = np.concatenate([tr.d_weight[:, j] * tr.d_meas[:, j], [np.sqrt(lam)]])
        np.testing.assert_allclose(gain[j], np.linalg.lstsq(a[:, None], b, rcond=None)[0][0], rtol=1e-12)
    for j in range(4):     # min sum w^2 (t_sim + b - t_meas)^2
        w = tr.t_weight[:, j]
        ref = np.linalg.lstsq(w[:, None], w * (tr.t2_meas[:, j] - t_sim[:, j]), rcond=None)[0][0]
        np.testing.assert_allclose(offset[j], ref, rtol=1e-12)
    assert offset[4] == 0.0                                            # no weight: no offset
    g_j, o_j = residuals.sensor_errors(tr, jnp.asarray(d_sim), jnp.asarray(t_sim), jnp)
    np.testing.assert_allclose(np.asarray(g_j), gain, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(o_j), offset, rtol=1e-13)
    off = dataclasses.replace(tr, sensor_model=np.zeros(2))            # the recipe's switches off
    g0, o0 = residuals.sensor_errors(off, d_sim, t_sim, np)
    assert np.all(g0 == 1.0) and np.all(o0 == 0.0)


def dataset_at_truth(folder, truth_path, pid):
    """A participant's trials of a generated dataset with everything at the generator's truth
    (parameters, set-up, channel delays)."""
    ds = datasets.load(folder)
    doc = json.loads(Path(truth_path).read_text())
    trials = [t for t in problem.raw_trials_from_dataset(ds) if t.participant == pid]
    truth = params.from_flat(truth_of(pid, truth_path), trials[0].base)
    delays = lambda tid: (doc["trials"][tid]["delays_s"]["draw_wire"], doc["trials"][tid]["delays_s"]["torque"])
    trials = [dataclasses.replace(t, base=truth, delays_s=delays(t.trial_id)) for t in trials]
    return trials, truth, doc


@pytest.fixture(scope="module")
def bundled_at_truth():
    """P01's six trials of the bundled dataset at the truth."""
    return dataset_at_truth(BUNDLED, TRUTH, "P01")


def at_truth(trials, truth, **kw):
    cfg = FitConfig(device=("sliders.P3.stiffness_n_per_m",), participant=("shoulder.l0_m",), fit_offsets=True,
                    displacement_noise_m=NOISE_D, torque_noise_nm=NOISE_T, jacobian="fd", backend="native", **kw)
    pb = problem.build_problem(trials, cfg, base=truth)
    _, _, r_t = pb.evaluate(pb.u0)
    return pb, cfg, results.chi_square_check(r_t, pb.batch, pb.layout.size, cfg)


def test_the_truth_costs_noise_alone_once_the_offsets_are_profiled(bundled_at_truth):
    """Issue 20's first criterion: at the truth the weighted cost is within 10 % of its expected value
    (measured 0.962); without the offsets the 0.15 N*m biases cost 6.8 times that."""
    trials, truth, _ = bundled_at_truth
    _, _, chi = at_truth(trials, truth)
    assert abs(chi["ratio"] - 1.0) < 0.10, chi
    assert "noise alone" in chi["verdict"] or abs(chi["z"]) > 3      # the verdict follows z
    _, _, without = at_truth(trials, truth, torque_offsets=False)
    assert without["ratio"] > 3.0 and without["verdict"].startswith("model error"), without
    _, _, gains = at_truth(trials, truth, draw_wire_gain_sd=1e-3)
    assert gains["mean_square"]["d"] <= chi["mean_square"]["d"]      # the gains take their share, no more
    assert abs(gains["ratio"] - 1.0) < 0.10


def test_a_fresh_cohort_at_its_truth_costs_noise_alone(tmp_path):
    """The same on a cohort of another seed (two participants, Experiments I and III at the bundled
    protocol's 30 deg/s, native engine).  Measured 0.95-0.96.  (At 60 deg/s the truth costs 1.15-1.5:
    d3 and T2 show the drives' reference rebuilt from the measured angles lagging the faster ramps --
    model error of the fit's set-up, not of the sensors.)"""
    cfg = cohort.CohortConfig(participants=2, seed=77, protocol=(cohort.TrialPlan("I_p90", "I", plane_deg=90.0),
                                                                 cohort.TrialPlan("III_a120", "III", plane_deg=120.0)),
                              settle_s=0.2, hold_s=0.3)
    cohort.simulate_cohort(cfg, tmp_path / "c", backend="native")
    for pid in ("P01", "P02"):
        trials, truth, _ = dataset_at_truth(tmp_path / "c" / "dataset", tmp_path / "c" / "truth.json", pid)
        assert len(trials) == 2
        _, _, chi = at_truth(trials, truth)
        _, _, without = at_truth(trials, truth, torque_offsets=False)
        assert abs(chi["ratio"] - 1.0) < 0.10 and without["ratio"] > 1.5, (pid, chi, without)


def test_the_profiled_offsets_are_the_generators_biases(bundled_at_truth):
    """Per trial and sensor, the offset found at the truth against the bias the generator drew (0.15 N*m
    sd): within 0.03 N*m (the noise's share over ~1,000 samples is 2 mN*m; the rest is the drives'
    feed-forward built from the noisy measured torques)."""
    trials, truth, doc = bundled_at_truth
    pb, cfg, _ = at_truth(trials, truth, draw_wire_gain_sd=1e-3)
    gains, offsets = pb.sensor_errors(pb.u0)
    table = results.sensor_error_table(pb.layout, gains, offsets, cfg)
    err = []
    for tid, entry in table.items():
        bias = doc["trials"][tid]["torque_bias_nm"]
        err += [entry["torque_offset_nm"][f"T{j}"] - bias[f"R{j}"] for j in range(1, 6)]
        assert set(entry["draw_wire_gain"]) == {"d1", "d2", "d3"}
    assert np.abs(err).max() < 0.03, np.round(err, 3)
    assert np.std([b for t in table for b in doc["trials"][t]["torque_bias_nm"].values()]) > 0.05  # not vacuous


def test_projected_jacobian_gives_the_joint_fits_intervals(bundled_at_truth):
    """Variable projection: the covariance of the fitted parameters from the profiled residual's Jacobian
    (central differences) equals the parameters' block of the covariance of the joint fit (parameters
    and every offset as unknowns), whose Jacobian is the unprofiled one plus one column per offset."""
    trials, truth, _ = bundled_at_truth
    trials = trials[:2]
    pb, _, _ = at_truth(trials, truth)
    _, J_proj, _ = pb.evaluate(pb.u0, jacobian="fd")
    off = dataclasses.replace(pb, batch=dataclasses.replace(pb.batch, sensor_model=np.zeros_like(pb.batch.sensor_model)))
    _, J0, _ = off.evaluate(pb.u0, jacobian="fd")
    m = pb.batch.t_meas.shape[1]
    cols = []                   # d r / d offset: the torque rows' weights of one (trial, channel)
    for i in range(len(trials)):
        for j in range(5):
            c = np.zeros(J0.shape[0])
            rows = i * 8 * m + 3 * m + np.arange(m) * 5 + j
            c[rows] = pb.batch.t_weight[i, :, j]
            cols.append(c)
    J_joint = np.concatenate([J0, np.stack(cols, axis=1)], axis=1)
    n = J0.shape[1]
    cov_joint = np.linalg.inv(J_joint.T @ J_joint)[:n, :n]
    cov_proj = np.linalg.inv(J_proj.T @ J_proj)
    np.testing.assert_allclose(np.sqrt(np.diag(cov_proj)), np.sqrt(np.diag(cov_joint)), rtol=1e-3)
    cov_naive = np.linalg.inv(J0.T @ J0)        # offsets ignored: too narrow where they correlate
    assert np.any(np.sqrt(np.diag(cov_naive)) < 0.99 * np.sqrt(np.diag(cov_joint)))


def test_chi_square_verdicts():
    """Overstated noise levels, noise alone and model error, on residuals of known distribution."""
    rng = np.random.default_rng(3)
    m, n_t = 500, 2
    w = np.ones((n_t, m, 3)), np.ones((n_t, m, 5))
    batch = residuals.TrialData(None, None, None, np.zeros((n_t, m)), None, None, w[0], w[1], None)
    cfg = FitConfig()
    verdict = lambda scale: results.chi_square_check(rng.normal(0, scale, (n_t, 8 * m)), batch, 4, cfg)
    assert verdict(1.0)["verdict"].startswith("noise alone")
    assert verdict(0.5)["verdict"].startswith("noise levels stated too high")
    high = verdict(1.3)
    assert high["verdict"].startswith("model error") and abs(high["ratio"] - 1.69) < 0.1


def test_noise_levels_a_recipe_does_not_state_are_estimated_both_ways(tmp_path):
    """A recipe without ``displacement_noise_m`` starts from the draw-wire's datasheet level and the
    fit's second stage takes the level the residuals show, lower or higher; a stated level stays (or,
    with ``reweight_channels``, only rises)."""
    from types import SimpleNamespace

    from coexos_id.identify import run
    from coexos_id.identify.config import DATASHEET_NOISE
    recipe = tmp_path / "r.toml"
    recipe.write_text('[fit]\nparticipant = ["shoulder.l0_m"]\ntorque_noise_nm = 0.2\n')
    cfg = FitConfig.load(recipe)
    assert cfg.estimate_displacement_noise and not cfg.estimate_torque_noise
    assert cfg.displacement_noise_m == DATASHEET_NOISE["displacement_noise_m"] and cfg.torque_noise_nm == 0.2
    rng = np.random.default_rng(0)
    m, n_t = 2000, 1
    batch = residuals.TrialData(None, None, None, np.zeros((n_t, m)), None, None, np.ones((n_t, m, 3)),
                                np.ones((n_t, m, 5)), None)
    aux = np.concatenate([rng.normal(0, 0.5, (n_t, 3 * m)), rng.normal(0, 2.0, (n_t, 5 * m))], axis=1)
    cfg2 = run.reweighted_config(cfg, SimpleNamespace(aux=aux), batch)
    assert cfg2.displacement_noise_m == pytest.approx(0.5e-4, rel=0.05) and cfg2.torque_noise_nm == 0.2
    assert not (cfg2.estimate_displacement_noise or cfg2.estimate_torque_noise)
    both = run.reweighted_config(dataclasses.replace(cfg, reweight_channels=True), SimpleNamespace(aux=aux), batch)
    assert both.displacement_noise_m == pytest.approx(0.5e-4, rel=0.05)
    assert both.torque_noise_nm == pytest.approx(0.4, rel=0.05)
    stated = run.reweighted_config(dataclasses.replace(cfg, estimate_displacement_noise=False, reweight_channels=True),
                                   SimpleNamespace(aux=aux), batch)
    assert stated.displacement_noise_m == DATASHEET_NOISE["displacement_noise_m"]     # a floor when stated


def test_a_fit_of_device_and_participant_with_sensor_errors_reaches_the_noise(fit_sim):
    """Issue 20's cohort criterion on a fit of the P3 slider (spring, friction) and the participant (tissue,
    l0) from Experiments I and III whose data carry a bias per torque sensor and a gain per draw wire:
    at the optimum the d3 and torque residuals are the noise (within 20 %), chi^2 is its expected value
    (within 10 %), the springs within 2 % and the friction within 10 % of the truth, the offsets found
    are the biases drawn.  (Coverage over seeds with these data: fit/README.md, "Sensor errors".)  At the
    paper's 30 deg/s: at 60 deg/s the fast ramps' model error (the drives' reference rebuilt from the
    measured angles) shows once the feed-forward's torque is low-passed -- P3's spring +3.4 %, against +0.4 %
    here (fit/README.md, "Feed-forward torque")."""
    from coexos_id.experiments import protocol
    from coexos_id.experiments import simulate as experiments
    from coexos_id.identify.run import run_fit
    from coexos_id.physics import backend
    from coexos_id.physics.forces import default_sim_config
    device, participant = ("sliders.P3.stiffness_n_per_m", "sliders.P3.coulomb_n"), \
        ("tissue.upper_arm.elastic_n_per_m", "shoulder.l0_m")
    rng = np.random.default_rng(20261218)
    flat = params.to_flat(params.default_params())
    for n in device + participant:
        flat[n] *= rng.uniform(0.8, 1.25)
    truth = params.from_flat(flat)
    noise_d, trials, biases = 2e-4, [], {}
    for e in ("I", "III"):
        spec = protocol.experiment(e, speed_deg_s=30.0, settle_s=0.2, hold_s=0.3)
        q, qd, _ = protocol.reference(spec, fit_sim.dt)
        cols = experiments.trial_columns(fit_sim, backend.rollout(fit_sim, truth, spec.condition(), q, qd,
                                                                  default_sim_config(), backend="native"))
        for c, g in zip(residuals.CHANNELS_D, 1.0 + rng.normal(0, 1e-3, 3)):
            cols[c] = g * cols[c] + rng.normal(0, noise_d, cols[c].shape)
        biases[e] = rng.normal(0, 0.15, 5)
        for j, c in enumerate(residuals.CHANNELS_T):
            cols[c] = cols[c] + biases[e][j] + rng.normal(0, NOISE_T, cols[c].shape)
        cond = spec.condition()
        trials.append(problem.RawTrial(e, "p01", cols, np.asarray(cond.lock), np.asarray(cond.strapped), e))
    cfg = FitConfig(device=device, participant=participant, fit_offsets=False, max_iterations=14, tolerance=1e-6,
                    displacement_noise_m=noise_d, torque_noise_nm=NOISE_T, jacobian="fd", draw_wire_gain_sd=1e-3)
    res = run_fit(trials, cfg, progress=False, sim=fit_sim)
    rms = res.residual_rms
    print("residual RMS", rms, "chi2", res.chi_square["verdict"], "x", dict(zip(res.layout.labels(), res.x)))
    assert abs(rms["d3_mm"] / (noise_d * 1e3) - 1.0) < 0.2, rms
    assert all(abs(rms[f"T{j}_nm"] / NOISE_T - 1.0) < 0.2 for j in range(1, 6)), rms
    assert abs(res.chi_square["ratio"] - 1.0) < 0.1, res.chi_square
    got = dict(zip(res.layout.labels(), res.x))
    assert abs(got["sliders.P3.stiffness_n_per_m"] / flat["sliders.P3.stiffness_n_per_m"] - 1) < 0.02
    assert abs(got["sliders.P3.coulomb_n"] / flat["sliders.P3.coulomb_n"] - 1) < 0.10
    for e in ("I", "III"):
        found = np.array(list(res.sensor_errors[e]["torque_offset_nm"].values()))
        assert np.abs(found - biases[e]).max() < 0.03, (e, found, biases[e])


def test_the_offsets_out_of_the_feedforward_take_the_biases_model_error_away(fit_sim):
    """The drives' feed-forward reads the measured torque; a sensor's bias in it is a torque no drive
    applied (the joint moves by bias / kp, the straps with it).  At the truth of test_fit.py's recovery
    problem (seed 202, biases and gains in the data) the cost is far above that of the same data without
    sensor errors (measured 3,431 against 3,241); with the offsets found at the truth out of the
    feed-forward (``run.feedforward_tare``) it is back within 1 % (measured 3,262), and a second update
    moves the offsets by 1.2e-3 N*m, a fortieth of the noise (one stage is enough)."""
    from test_fit import FITTED_DEVICE, FITTED_PARTICIPANT, NOISE_D, _trials, _truth

    from coexos_id.identify import run
    truth = _truth(202)
    flat = params.to_flat(truth)
    cfg = FitConfig(device=FITTED_DEVICE, participant=FITTED_PARTICIPANT, fit_offsets=False,
                    displacement_noise_m=NOISE_D, torque_noise_nm=NOISE_T, timestep_s=0.001, substeps=10,
                    jacobian="fd")
    costs = {}
    for errors in (False, True):
        trials = _trials(fit_sim, truth, ("I", "III"), seed=22, sensor_errors=errors)
        pb = problem.build_problem(trials, cfg, sim=fit_sim)
        u = np.asarray(residuals.to_unconstrained(np.array([flat[lab.split("/")[-1]] for lab in pb.layout.labels()]),
                                                  pb.lo, pb.hi))
        costs[errors] = pb.cost(u)
    tare = run.feedforward_tare(pb, cfg, u)
    tared = problem.build_problem(trials, cfg, sim=fit_sim, torque_tare_nm=tare, reuse=pb)
    costs["tared"] = tared.cost(u)
    print("truth costs: no sensor errors, biases, biases out of the feed-forward", costs)
    assert costs[True] > costs[False] + 100.0
    assert abs(costs["tared"] / costs[False] - 1.0) < 0.01
    assert np.abs(tared.sensor_errors(u)[1] - tare).max() < 0.1 * NOISE_T
    assert run.feedforward_tare(pb, dataclasses.replace(cfg, drive_feedforward=False), u) is None
    assert run.feedforward_tare(pb, dataclasses.replace(cfg, torque_offsets=False), u) is None
