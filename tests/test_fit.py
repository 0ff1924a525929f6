"""Identification: recovery of known parameters from simulated, noisy trials; the fit's guards.

Truth differs from the start values and from anything used in development (a seeded random draw);
the data is simulated with the same time step as the fit, with sensor noise added.
"""

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from coexos_id.experiments import protocol
from coexos_id.experiments import simulate as experiments
from coexos_id.identify import problem, results, uncertainty
from coexos_id.identify.config import (
    FitConfig,
    FitError,
)
from coexos_id.identify.run import run_fit
from coexos_id.model import paramfile, params
from coexos_id.physics import backend
from coexos_id.physics.forces import default_sim_config

# Not drives.R2.coulomb_nm: the torque sensors sit on the output side of the gears, and the fit's
# drives follow the measured angles, so a drive's friction changes neither the simulated motion nor
# the simulated sensor torque -- it is identifiable only from motor currents (measured: -92 % with a
# 95 % interval of [-100 %, +2,430 %] when it was fitted here at 1 ms).  Since session 6 the fit's
# drives carry no gear friction at all and refuse it as an unknown (fit/README.md "Drive friction").
FITTED_DEVICE = ("sliders.P3.stiffness_n_per_m", "sliders.P3.coulomb_n")
FITTED_PARTICIPANT = ("tissue.upper_arm.elastic_n_per_m", "shoulder.l0_m")
NOISE_D, NOISE_T = 2e-4, 0.05
BUNDLED = Path(__file__).resolve().parent.parent / "datasets" / "bundled" / "dataset"


def _truth(seed=20261213):
    rng = np.random.default_rng(seed)
    flat = params.to_flat(params.default_params())
    for n in FITTED_DEVICE + FITTED_PARTICIPANT:
        flat[n] *= rng.uniform(0.8, 1.25)
    return params.from_flat(flat)


def _trials(sim, truth, experiments_, seed, sensor_errors=False):
    """Noisy trials simulated at ``truth`` on the native engine (test_parity.py: native = MJX)."""
    rng = np.random.default_rng(seed)
    out = []
    for e in experiments_:
        spec = protocol.experiment(e, speed_deg_s=60.0, settle_s=0.2, hold_s=0.3)
        q, qd, _ = protocol.reference(spec, sim.dt)
        traj = backend.rollout(sim, truth, spec.condition(), q, qd, default_sim_config(), "native")
        cols = experiments.trial_columns(sim, traj)
        for c in ("d1_m", "d2_m", "d3_m"):
            cols[c] = cols[c] + rng.normal(0, NOISE_D, cols[c].shape)
        for j in range(1, 6):
            cols[f"torque_R{j}_nm"] = cols[f"torque_R{j}_nm"] + rng.normal(0, NOISE_T, cols["time_s"].shape)
        # The sensors' own errors (experiments/sensors.py): a bias per torque sensor, a gain per draw wire.
        if sensor_errors:
            for c, g in zip(("d1_m", "d2_m", "d3_m"), 1.0 + rng.normal(0, 1e-3, 3)):
                cols[c] = g * cols[c]
            for j, b in enumerate(rng.normal(0, 0.15, 5), start=1):
                cols[f"torque_R{j}_nm"] = cols[f"torque_R{j}_nm"] + b
        cond = spec.condition()
        out.append(problem.RawTrial(e, "p01", cols, np.asarray(cond.lock), np.asarray(cond.strapped), e))
    return out


@pytest.fixture(scope="module")
def recovery(fit_sim):
    truth = _truth()
    trials = _trials(fit_sim, truth, ("I", "III"), seed=7)
    cfg = FitConfig(device=FITTED_DEVICE, participant=FITTED_PARTICIPANT, fit_offsets=False,
                            max_iterations=14, tolerance=1e-6, displacement_noise_m=NOISE_D,
                            torque_noise_nm=NOISE_T, timestep_s=0.001, substeps=10, jacobian="fd",
                            reweight_channels=True, torque_offsets=False)
    result = run_fit(trials, cfg, progress=False, sim=fit_sim)
    return truth, result, cfg


def _relative_errors(recovery):
    truth, res, _ = recovery
    flat = params.to_flat(truth)
    got = dict(zip(res.layout.labels(), res.x))
    rel = {n: abs(got[lab] - flat[n]) / abs(flat[n])
           for lab in res.layout.labels() for n in [lab.split("/")[-1]]}
    print({k: f"{v:.2%}" for k, v in rel.items()})
    return rel


def test_recovers_friction_and_shoulder(recovery):
    rel = _relative_errors(recovery)
    assert rel["sliders.P3.coulomb_n"] < 0.10                  # friction within 10 %
    assert rel["shoulder.l0_m"] < 0.02
    assert recovery[1].converged          # measured: 9 iterations, then 3 after reweighting


def test_fit_reaches_the_optimum(recovery, fit_sim):
    """The fit ends at or below the cost of the truth, and near the noise floor.

    At a 2 ms step it stopped at 6,396 against 4,381 at the truth (fit/README.md "Time step"): P3's
    stick-slip was under-resolved and the cost rough.  At 1 ms with exact JVPs it stalled above the
    truth (4,724 after 8 iterations at tolerance 1e-3, 4,399 after 14 at 1e-6, crawling along the
    P3-spring/tissue valley: singular values 100 / 25 / 4.5 / 0.026); with the fixture's central
    differences it converges in 9 iterations to 4,355.2 against 4,359 at the truth, and after
    reweighting to 3,301.8 against 3,305.3 (fit/README.md "Jacobians").  The truth's own cost is above the noise floor (0.5 chi^2 of n residuals:
    n/2 +- sqrt(n/2)) by what the drive feed-forward cannot reproduce (fit/README.md); the end cost
    may be below the truth's by that much, no more.
    """
    truth, res, cfg = recovery
    noise = res.uncertainty.get("reweighted_noise")      # the truth's cost at the weights the fit ended with
    if noise:
        cfg = dataclasses.replace(cfg, reweight_channels=False, displacement_noise_m=noise["displacement_m"],
                                  torque_noise_nm=noise["torque_nm"])
    at_truth = problem.build_problem(res.trials, cfg, base=truth, sim=fit_sim).cost()
    n = np.count_nonzero(res.residuals_by_trial)           # padding carries zero weight
    end = res.cost_history[-1]
    print(f"end cost {end:.1f}, at the truth {at_truth:.1f}, noise floor {n / 2:.0f}; history",
          np.round(res.cost_history))
    assert end <= at_truth + 2 * np.sqrt(n / 2)            # not stuck above the truth
    assert end > n / 2 - 4 * np.sqrt(n / 2)                # and not fitting the noise
    # The truth costs what the noise alone gives, within 3 standard deviations of chi^2/2: no model
    # error left that the noise would not hide (before the drives lost their gear friction, session 6:
    # 4,359 against 3,360 +- 58, the spikes at R2's reversals; fit/README.md "Drive friction").
    assert at_truth < n / 2 + 3 * np.sqrt(n / 2)


def test_recipe_refuses_drive_friction_bad_start_transients_and_bad_considered_parameters(fit_sim, tmp_path):
    """The fit's drives carry no gear friction (it acts behind the torque sensors): asking to fit it is an error;
    so are a negative start transient and [fit.consider] entries that are unknown, fitted or not positive."""
    raw = problem.RawTrial("t1", "p01", {}, np.zeros(6), np.ones(2), "I")
    cfg = FitConfig(device=("sliders.P3.stiffness_n_per_m", "drives.R2.coulomb_nm"), participant=(),
                            fit_offsets=False)
    with pytest.raises(FitError, match=r"drives\.R2\.coulomb_nm: .*cannot be fitted"):
        problem.build_problem([raw], cfg, sim=fit_sim)
    with pytest.raises(FitError, match="start_transient_s"):
        problem.build_problem([raw], dataclasses.replace(cfg, device=FITTED_DEVICE, start_transient_s=-1.0),
                              sim=fit_sim)
    for consider, msg in (((("geometry.d9_m", 0.002),), "unknown parameter 'geometry.d9_m'"),
                          ((("sliders.P3.stiffness_n_per_m", 2.0),), "is fitted"),
                          ((("drives.R2.armature_kg_m2", 0.1),), "cannot be considered")):
        with pytest.raises(FitError, match=msg):
            problem.build_problem([raw], dataclasses.replace(cfg, device=FITTED_DEVICE, consider=consider),
                                  sim=fit_sim)
    recipe = tmp_path / "r.toml"
    recipe.write_text('[fit]\nmax_iterations = 2\n[fit.consider]\n"geometry.d0_m" = -0.002\n')
    with pytest.raises(FitError, match=r"r\.toml: \[fit\] consider: must be a table"):
        FitConfig.load(recipe)
    recipe.write_text('[fit]\n[fit.consider]\n"geometry.d0_m" = 0.002\n"arm.forearm_length_m" = 5e-3\n')
    assert FitConfig.load(recipe).consider == (("arm.forearm_length_m", 0.005), ("geometry.d0_m", 0.002))


def test_recovers_spring_and_tissue(recovery):
    """Issue 4: spring stiffness within 2 %; the tissue in series with it within 10 % (at 2 ms: 4.2 % / 10.7 %;
    at 1 ms: 0.34 / 0.61 % with exact JVPs after 14 iterations, 0.015 / 0.128 % with central differences)."""
    rel = _relative_errors(recovery)
    assert rel["sliders.P3.stiffness_n_per_m"] < 0.02          # stiffness within 2 %
    assert rel["tissue.upper_arm.elastic_n_per_m"] < 0.10


def test_confidence_intervals_cover_the_truth(recovery):
    """95 % intervals contain the truth for >= 3 of the 4 parameters, every truth lies inside the 99.9 %
    interval (1.68 x as wide), and the intervals are not uselessly wide.

    One truth and one noise draw cannot check a 95 % coverage: honest intervals all cover 4 parameters
    in 81 % of draws, so "all 4" failed by chance one run in five (it did on 2026-12-17, on an AMD EPYC
    VM, with l0's interval [-0.11 %, -0.00 %] of the truth: 1.0 half-width from its centre). Simulated
    with 200,000 draws of 4 independent normal estimates: honest intervals pass this test in 98 % of
    draws, intervals 1.7 x too narrow fail it in 35 %, 2 x too narrow in 52 %. The coverage over draws
    is test_recovery_and_coverage_over_repeated_seeds.
    """
    truth, res, _ = recovery
    flat = params.to_flat(truth)
    lo, hi = res.ci95
    t = np.array([flat[lab.split("/")[-1]] for lab in res.layout.labels()])
    covered = (lo <= t) & (t <= hi)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    z = np.abs(t - centre) / (half / 1.959964)                  # the truth's distance in standard deviations
    width = (hi - lo) / np.abs(res.x)
    print("uncertainty", res.uncertainty)
    print({lab: f"[{a / v - 1:+.2%}, {b / v - 1:+.2%}] covered={c} z={zz:.2f}"
           for lab, a, b, v, c, zz in zip(res.layout.labels(), lo, hi, t, covered, z)})
    assert covered.sum() >= 3, list(zip(res.layout.labels(), lo, res.x, hi))
    assert np.all(z < 3.29), dict(zip(res.layout.labels(), z))    # 99.9 % two-sided
    assert np.all(hi > lo)
    assert np.all(width < 0.5), width              # honest the other way: narrower than +-25 % of the value


def test_held_out_trial_d3_error(recovery, fit_sim):
    truth, res, _ = recovery
    fitted = res.params_by_participant["p01"]
    spec = protocol.experiment("II", speed_deg_s=60.0, settle_s=0.2, hold_s=0.3)
    q, qd, _ = protocol.reference(spec, fit_sim.dt)
    a, b = (backend.rollout(fit_sim, p, spec.condition(), q, qd, default_sim_config(), "native")
            .qpos[:, fit_sim.idx.slider_qpos[2]] for p in (truth, fitted))
    rms_mm = float(np.sqrt(np.mean((a - b) ** 2)) * 1e3)
    print(f"held-out Experiment II d3 RMS error {rms_mm:.3f} mm")
    assert rms_mm < 2.0


def test_outputs_are_complete_and_loadable(recovery, tmp_path):
    _, res, cfg = recovery
    paths = results.write_results(res, cfg, tmp_path / "fit")
    p = paramfile.load(paths["params"])
    assert float(p.device.sliders.stiffness_n_per_m[2]) == pytest.approx(res.x[0])
    page = (tmp_path / "fit" / "report" / "report.html").read_text()
    assert page.count("<img") >= 4 and res.chi_square["verdict"][:20] in page
    doc = json.loads(paths["params"].read_text())
    assert doc["sensor_errors"] == res.sensor_errors and doc["diagnostics"]["chi_square"]["dof"] > 1000
    with pytest.raises(FileExistsError):
        results.write_results(res, cfg, tmp_path / "fit")


def test_central_difference_jacobians_match_the_exact_ones(fit_sim):
    """``jacobian = "fd"`` (central differences per trial, no JVP) gives the exact mode's curvature.

    Compared through what the fit makes of the Jacobian: the singular values of the identifiability
    analysis and the parameter covariance, on a 1 s slice of Experiment III at the fit's 1 ms step.
    """
    raw = _trials(fit_sim, _truth(), ("III",), seed=3)[0]
    raw = dataclasses.replace(raw, columns={k: v[:100] for k, v in raw.columns.items()})
    out = {}
    for mode in ("loop", "fd"):
        cfg = FitConfig(device=FITTED_DEVICE, participant=FITTED_PARTICIPANT, fit_offsets=False,
                                max_iterations=0, jacobian=mode, intervals="gauss-newton",
                                displacement_noise_m=NOISE_D, torque_noise_nm=NOISE_T,
                                timestep_s=0.001, substeps=10)
        out[mode] = run_fit([raw], cfg, progress=False, sim=fit_sim)
    a, b = out["loop"], out["fd"]
    print("singular values exact", a.singular_values, "fd", b.singular_values)
    np.testing.assert_allclose(b.singular_values, a.singular_values, rtol=1e-3)
    np.testing.assert_allclose(np.sqrt(np.diag(b.cov_u)), np.sqrt(np.diag(a.cov_u)), rtol=1e-3)
    assert a.singular_values.min() > 0


def test_fit_with_an_optax_optimiser(fit_sim, tmp_path):
    """``coexos-id fit`` with ``optimizer = "adam"``: the recipe is read, the steps lower the cost,
    the best point's residuals are reported and the recipe is recorded (4 Adam steps on the 1 s slice
    of Experiment III of the Jacobian test; measured over 60 steps: 1,568 -> 1,458 where 12 of
    Levenberg-Marquardt stopped at 1,527 on this weakly informative slice)."""
    raw = _trials(fit_sim, _truth(), ("III",), seed=3)[0]
    raw = dataclasses.replace(raw, columns={k: v[:100] for k, v in raw.columns.items()})
    recipe = tmp_path / "adam.toml"
    recipe.write_text('[fit]\noptimizer = "adam"\nlearning_rate = 0.05\nmax_iterations = 4\n'
                      'jacobian = "fd"\nfit_offsets = false\nintervals = "gauss-newton"\n'
                      f'displacement_noise_m = {NOISE_D}\ntorque_noise_nm = {NOISE_T}\n')
    cfg = dataclasses.replace(FitConfig.load(recipe), device=FITTED_DEVICE, participant=FITTED_PARTICIPANT)
    res = run_fit([raw], cfg, progress=False, sim=fit_sim)
    h = res.cost_history
    print("adam history", np.round(h, 1))
    # The recipe profiles the torque offsets: a second stage of 4 steps with them out of the feed-forward.
    assert len(h) == 5 and res.iterations == 8 and len(res.uncertainty["feedforward_torque_tare_nm"]) == 1
    assert np.all(np.diff(h) < 0) and h[-1] < 0.98 * h[0]       # second stage 461.5 -> 418.6 measured
    assert 0.5 * float(np.sum(res.residuals_by_trial ** 2)) == pytest.approx(min(h))
    doc = results.results_document(res, cfg)
    assert doc["diagnostics"]["config"]["optimizer"] == "adam"


def test_a_precision_other_than_the_recipes_is_named(fit_sim, caplog):
    """The recipe's ``x64`` is a process setting: a fit run from Python without it set says so."""
    from coexos_id.data import datasets
    trials = problem.raw_trials_from_dataset(datasets.load(BUNDLED))[:1]
    with caplog.at_level(logging.WARNING, logger="coexos_id.identify"):
        pb = problem.build_problem(trials, FitConfig(x64=False, fit_offsets=False), sim=fit_sim)
    assert "asks for float32 but JAX runs in float64" in caplog.text
    assert "jaxsetup.configure(x64=False)" in caplog.text
    assert pb.u0.dtype == np.float64


def test_bad_recipes_are_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[fit]\ndevice = ["sliders.P9.*"]\n')
    with pytest.raises(FitError, match="matches no parameter"):
        run_fit([problem.RawTrial("t", "p", {}, np.zeros(6), np.ones(2))], FitConfig.load(bad))
    bad.write_text('[fit]\nmax_iteration = 3\n')
    with pytest.raises(FitError, match="unknown key"):
        FitConfig.load(bad)
    bad.write_text('[fit]\noptimizer = "newton"\n')
    with pytest.raises(FitError, match=r"bad.toml: \[fit\] optimizer: 'newton': choose one of"):
        FitConfig.load(bad)
    bad.write_text('[fitt]\nmax_iterations = 3\n')             # a misspelled table is not ignored
    with pytest.raises(FitError, match=r"\['fitt'\] outside the \[fit\] table"):
        FitConfig.load(bad)


def test_prior_files_are_read_with_their_cohort_spread(tmp_path):
    """``--prior``: the parameters and each participant parameter's cohort std; a bad spread is named."""
    good = paramfile.save(params.default_params(), tmp_path / "prior.json", extra={"cohort": {
        "tissue.upper_arm.elastic_n_per_m": {"mean": 120.0, "std": 12.5, "unit": "N/m"},
        "shoulder.l0_m": {"mean": 0.18, "std": None, "unit": "m"}}})
    p, std = results.load_prior(good)
    assert std == {"tissue.upper_arm.elastic_n_per_m": 12.5}
    assert params.to_flat(p) == params.to_flat(params.default_params())
    bad = paramfile.save(params.default_params(), tmp_path / "bad.json", extra={"cohort": {
        "shoulder.l0_m": {"mean": 0.18, "std": "wide", "unit": "m"}}})
    with pytest.raises(FitError, match=r"bad.json: cohort.shoulder.l0_m.std must be a non-negative"):
        results.load_prior(bad)
    worse = paramfile.save(params.default_params(), tmp_path / "worse.json", extra={"cohort": [1, 2]})
    with pytest.raises(FitError, match="worse.json: 'cohort' must map"):
        results.load_prior(worse)


def test_considered_setup_error_moves_the_fit_as_predicted(recovery, fit_sim):
    """A set-up measured 0.5 mm off moves the estimates as ``uncertainty.consider_shifts`` says; first order does not.

    Data from the truth with d0 (R2 above the GH) 0.5 mm higher than the fit holds it, the same noise:
    the refit's move against the consider analysis's -1 sd refit (the fit's d0 0.5 mm below what made
    the data) and against the first-order shift of ``uncertainty.consider_covariance``.  Compared on l0 and
    P3's Coulomb friction; the P3 spring and the tissue in series with it sit in a valley (singular
    value 0.026 of 100) along which no short refit says where it ends.
    """
    truth, res, cfg = recovery
    sd = 5e-4
    cfg = dataclasses.replace(cfg, reweight_channels=False, consider=(("geometry.d0_m", sd),))
    pb = problem.build_problem(res.trials, cfg, sim=fit_sim, u_start=res.u)
    shifts, labels, _ = uncertainty.consider_shifts(pb, res.u, cfg)
    assert labels == ["p01/geometry.d0_m"] and shifts.shape == (4, 2)
    flat = params.to_flat(truth)
    flat["geometry.d0_m"] += sd
    shifted = _trials(fit_sim, params.from_flat(flat), ("I", "III"), seed=7)
    refit = run_fit(shifted, dataclasses.replace(cfg, max_iterations=8), progress=False,
                            sim=fit_sim, u_start=res.u)
    moved, predicted = refit.u - res.u, shifts[:, 1]
    _, J, _ = pb.evaluate(res.u, "recipe")
    C = 0.5 * (pb.with_fixed_shift("geometry.d0_m", sd).evaluate(res.u)[0]
               - pb.with_fixed_shift("geometry.d0_m", -sd).evaluate(res.u)[0])
    first_order = uncertainty.consider_covariance(J, C[:, None])[1][:, 0] * -1.0
    sd_u = np.sqrt(np.diag(res.cov_u))
    print("move in sd of the estimate: refit", moved / sd_u, "consider, -1 sd", predicted / sd_u,
          "+1 sd", shifts[:, 0] / sd_u, "first order", first_order / sd_u)
    k = [res.layout.labels().index(n) for n in ("sliders.P3.coulomb_n", "p01/shoulder.l0_m")]
    assert np.all(np.abs(moved[k]) > 3 * sd_u[k])         # moves the noise could not hide
    np.testing.assert_allclose(predicted[k[1]], moved[k[1]], rtol=0.35)
    # P3's Coulomb friction leans on the P3-spring valley: where an 8-iteration refit stops along it
    # depends on the machine's rounding (within 35 % of the prediction on session 12's CI
    # machine, 0.49x on session 13's VM, deterministically on each): the same sign, within 2.5x.
    assert np.sign(predicted[k[0]]) == np.sign(moved[k[0]])
    assert 1 / 2.5 < moved[k[0]] / predicted[k[0]] < 2.5
    assert np.abs(first_order[k[1]] - moved[k[1]]) > 2 * np.abs(predicted[k[1]] - moved[k[1]])
    # run_fit with [fit.consider] widens the intervals by what the refits moved: l0 by far the most
    considered = refit.uncertainty["considered"]
    print("considered", considered["parameters"], "sd inflation", considered["sd_inflation"])
    assert list(considered["parameters"]) == ["p01/geometry.d0_m"]
    assert considered["sd_inflation"][k[1]] > 3 and min(considered["sd_inflation"]) >= 1.0
    lo, hi = refit.ci95
    print("l0 interval with d0 considered", lo[k[1]], hi[k[1]], "truth", params.to_flat(truth)["shoulder.l0_m"])


@pytest.mark.slow
def test_recovery_and_coverage_over_repeated_seeds():
    """Issues 4 and 20's criteria over fresh truths and noise, with the sensors' own errors in the data
    (a bias per torque sensor and a gain per draw wire, per trial) and profiled out, not fitted by hand:
    springs 2 %, friction 10 %, 95 % intervals cover >= 90 %.  At the fit's default 0.5 ms step.

    These three seeds are a regression check, not the coverage estimate: over twelve truth seeds
    (101 ... 1212) 43 of 48 intervals cover at 0.5 ms (89.6 %; 91 of 96 over 24 seeds), against 33 of 48 at 1 ms (gains not
    profiled; 16 of 24 with them over six seeds), where the
    sliders' stick-slip makes the cost rough (session 12; fit/README.md, "Sensor errors", has the
    table).  About 25 s for the three fits on the 2-core VM."""
    from coexos_id.physics.sim import Simulator
    sim = Simulator(substeps=20, timestep=0.0005)
    cfg = FitConfig(device=FITTED_DEVICE, participant=FITTED_PARTICIPANT, fit_offsets=False,
                    max_iterations=14, tolerance=1e-6, displacement_noise_m=NOISE_D,
                    torque_noise_nm=NOISE_T, timestep_s=0.0005, substeps=20, jacobian="fd",
                    reweight_channels=True, torque_offsets=True, draw_wire_gain_sd=1e-3)
    covered, rel = [], []
    for truth_seed, noise_seed in ((101, 11), (202, 22), (303, 33)):
        truth = _truth(truth_seed)
        res = run_fit(_trials(sim, truth, ("I", "III"), seed=noise_seed, sensor_errors=True), cfg,
                      progress=False, sim=sim)
        flat = params.to_flat(truth)
        t = np.array([flat[lab.split("/")[-1]] for lab in res.layout.labels()])
        lo, hi = res.ci95
        covered.append((lo <= t) & (t <= hi))
        rel.append(np.abs(res.x / t - 1))
        print(truth_seed, dict(zip(res.layout.labels(), np.round(rel[-1], 4))), covered[-1])
    rel, covered = np.array(rel), np.array(covered)
    names = list(FITTED_DEVICE + FITTED_PARTICIPANT)
    assert np.all(rel[:, names.index("sliders.P3.stiffness_n_per_m")] < 0.02)
    assert np.all(rel[:, names.index("sliders.P3.coulomb_n")] < 0.10)
    assert covered.mean() >= 0.9, covered
