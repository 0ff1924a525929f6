"""The participant's measured set-up fitted with its measurement error as the prior (``[fit.measured]``).

A lab measures the set-up (R2 above the GH, strap positions, segment lengths, masses) to a few mm;
the bundled cohort's truth costs 7-14x its noise when the fit holds those measurements
(fit/README.md, "Measured set-up").  Here: data made with d0 2 mm above what the manifest says; held
fixed, the fit cannot reach the noise; fitted with a 2 mm prior, it recovers d0 inside its interval at
the noise's cost.  And the recipe's table is read and checked.
"""

import dataclasses

import numpy as np
import pytest

from coexos_id.experiments import protocol
from coexos_id.experiments import simulate as experiments
from coexos_id.identify import problem
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.run import run_fit
from coexos_id.model import params
from coexos_id.physics import backend
from coexos_id.physics.forces import default_sim_config

NOISE_D, NOISE_T = 1e-4, 0.05
D0_ERROR_M = 0.002          # the data's d0 above the one the fit is given (1 sd of the measurement)


@pytest.fixture(scope="module")
def shifted_setup(fit_sim):
    """Experiment I (60 deg/s, short holds) made with d0 2 mm above the default set-up, white noise."""
    flat = params.to_flat(params.default_params())
    flat["geometry.d0_m"] += D0_ERROR_M
    truth = params.from_flat(flat)
    spec = protocol.experiment("I", speed_deg_s=60.0, settle_s=0.2, hold_s=0.3)
    q, qd, _ = protocol.reference(spec, fit_sim.dt)
    traj = backend.rollout(fit_sim, truth, spec.condition(), q, qd, default_sim_config(), "native")
    cols = experiments.trial_columns(fit_sim, traj)
    rng = np.random.default_rng(5)
    for c in ("d1_m", "d2_m", "d3_m"):
        cols[c] = cols[c] + rng.normal(0, NOISE_D, cols[c].shape)
    for j in range(1, 6):
        cols[f"torque_R{j}_nm"] = cols[f"torque_R{j}_nm"] + rng.normal(0, NOISE_T, cols["time_s"].shape)
    cond = spec.condition()
    trial = problem.RawTrial("I", "p01", cols, np.asarray(cond.lock), np.asarray(cond.strapped), "I")
    cfg = FitConfig(device=(), participant=("shoulder.l0_m",), fit_offsets=False, torque_offsets=False,
                    displacement_noise_m=NOISE_D, torque_noise_nm=NOISE_T, timestep_s=0.001, substeps=10,
                    max_iterations=20, jacobian="fd", backend="native")
    return truth, [trial], cfg


def test_a_measured_setup_error_is_fitted_within_its_interval(shifted_setup, fit_sim):
    truth, trials, cfg = shifted_setup
    held = run_fit(trials, cfg, progress=False, sim=fit_sim)
    fitted = run_fit(trials, dataclasses.replace(cfg, measured=(("geometry.d0_m", 0.002),)), progress=False,
                     sim=fit_sim)
    labels = fitted.layout.labels()
    assert labels == ["p01/shoulder.l0_m", "p01/geometry.d0_m"]
    j = labels.index("p01/geometry.d0_m")
    d0 = params.to_flat(truth)["geometry.d0_m"]
    lo, hi = fitted.ci95[0][j], fitted.ci95[1][j]
    print("held: chi2", held.chi_square["ratio"], "fitted: chi2", fitted.chi_square["ratio"],
          "d0", fitted.x[j], [lo, hi], "truth", d0)
    assert held.chi_square["ratio"] > 1.5                  # the 2 mm shows as model error when held
    assert abs(fitted.chi_square["ratio"] - 1.0) < 0.10     # fitted: noise alone
    assert lo <= d0 <= hi
    assert abs(fitted.x[j] - d0) < 0.25 * D0_ERROR_M       # the data inform d0 far beyond its 2 mm prior
    assert hi - lo < 0.5 * 4 * 0.002


def test_the_prior_of_a_measured_entry_is_its_measurement(shifted_setup, fit_sim):
    """At the measured value with the table's sd, whatever the recipe's weak prior says."""
    _, trials, cfg = shifted_setup
    cfg = dataclasses.replace(cfg, prior_relative_std=1.0, measured=(("arm.upper_arm_mass_kg", 0.1),))
    pb = problem.build_problem(trials, cfg, sim=fit_sim)
    labels = pb.layout.labels()
    j, k = labels.index("p01/arm.upper_arm_mass_kg"), labels.index("p01/shoulder.l0_m")
    measured = params.to_flat(params.default_params())
    assert pb.prior.mean[j] == measured["arm.upper_arm_mass_kg"] and pb.prior.std[j] == 0.1
    assert pb.prior.std[k] == pytest.approx(measured["shoulder.l0_m"])        # the weak prior elsewhere


def test_the_recipe_table_is_read_and_checked(tmp_path, shifted_setup, fit_sim):
    rec = tmp_path / "r.toml"
    rec.write_text('[fit]\nparticipant = ["shoulder.l0_m"]\n[fit.measured]\n"geometry.d0_m" = 0.002\n'
                   '"arm.forearm_length_m" = 0.005\n')
    assert FitConfig.load(rec).measured == (("arm.forearm_length_m", 0.005), ("geometry.d0_m", 0.002))
    rec.write_text('[fit]\n[fit.measured]\n"geometry.d0_m" = -1\n')
    with pytest.raises(FitError, match="measured"):
        FitConfig.load(rec)
    _, trials, cfg = shifted_setup
    for bad in (("tissue.upper_arm.elastic_n_per_m", 10.0), ("geometry.d0", 0.002)):
        with pytest.raises(FitError, match="not a parameter of the participant's measured set-up"):
            problem.build_problem(trials, dataclasses.replace(cfg, measured=(bad,)), sim=fit_sim)
    both = dataclasses.replace(cfg, measured=(("geometry.d0_m", 0.002),), consider=(("geometry.d0_m", 0.002),))
    with pytest.raises(FitError, match="consider: geometry.d0_m is fitted"):
        problem.build_problem(trials, both, sim=fit_sim)


@pytest.mark.parametrize("recipe, prior", [("default.toml", None), ("new_patient.toml", "bench_calibration.json"),
                                           ("demo.toml", "bench_calibration.json")])
def test_every_recipe_sets_up_on_the_bundled_dataset(recipe, prior, capsys):
    """``fit --check`` of each recipe under fit/ on the bundled cohort: read, checked, set up, nothing run;
    the cohort recipe fits each participant's measured set-up."""
    from coexos_id.cli import main as cli
    from coexos_id.demo import BUNDLED, ROOT
    argv = ["fit", str(BUNDLED), "--config", str(ROOT / "fit" / recipe), "--check"]
    if prior:
        argv += ["--prior", str(BUNDLED.parent / prior)]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "nothing was run" in out
    if recipe == "default.toml":
        cfg = FitConfig.load(ROOT / "fit" / recipe)
        assert cfg.measured and all(f"  {n}\n" in out for n, _ in cfg.measured)
        assert cfg.estimate_displacement_noise and cfg.estimate_torque_noise     # from the residuals
        assert "the drives follow their logged reference;" in out and "  drives.R2.coulomb_nm\n" in out
    else:
        assert "the drives follow the measured angles with the feed-forward" in out


def test_the_cohort_recipe_fits_or_measures_everything_the_population_varies():
    """Every participant parameter that the cohort generator draws per person (``population.PARTICIPANT_SPREADS``)
    is fitted by ``fit/default.toml`` or measured ([fit.measured]).  One that is held at its default is model
    error: the girdle's damping (30 % spread) held at 200 N*s/m cost the bundled P02's truth d3 chi^2 1.6-1.9x
    its noise in Experiments I-II, and the fit moved P4's spring 3.7 % to make up for it (fit/README.md,
    "Feed-forward torque and the girdle's damping")."""
    import fnmatch

    from coexos_id.data import population
    from coexos_id.demo import ROOT
    cfg = FitConfig.load(ROOT / "fit" / "default.toml")
    measured = dict(cfg.measured)
    varied = [n for n in population.participant_names()
              if population.spread_for(n, population.PARTICIPANT_SPREADS).kind != "fixed"]
    held = [n for n in varied if n not in measured and not any(fnmatch.fnmatch(n, g) for g in cfg.participant)]
    assert len(varied) > 30 and not held, held
