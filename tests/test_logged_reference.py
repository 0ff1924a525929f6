"""The drives simulated from their logged reference (``drive_reference = "logged"``, ``fit/default.toml``).

A noise-free cohort (ideal sensors, exact measurements) at the generator's own step: at the generator's
truth, the fit's rollout from the logged reference ``ref_R*_rad`` with the drives' PD loop and friction
is the generator's run, so every residual is nil; the drives rebuilt from the measured angles and
torques (``drive_reference = "measured"``, the feed-forward) are not.  A trial without the logged
reference, or with a gap in it, is refused by name.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_sensor_errors import NOISE_D, NOISE_T, dataset_at_truth

from coexos_id.data import cohort, population
from coexos_id.experiments import sensors
from coexos_id.identify import problem
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.prepare import prepare

STEP_S = 0.00025                  # the generator's
SHORT = dict(protocol=(cohort.TrialPlan("I_p90", "I", plane_deg=90.0),
                       cohort.TrialPlan("IV_released", "IV", released=True)),
             speed_deg_s=60.0, settle_s=0.2, hold_s=0.3)


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    """P01's trials of a noise-free cohort at the generator's truth (parameters, set-up, channel delays)."""
    cfg = cohort.CohortConfig(participants=1, seed=5, timestep_s=STEP_S, sensors=sensors.SensorModel.ideal(),
                              measurement=population.MeasurementError.exact(), **SHORT)
    res = cohort.simulate_cohort(cfg, tmp_path_factory.mktemp("ideal"))
    return dataset_at_truth(res.dataset, res.truth, "P01")[:2]


def _at_truth(trials, truth, reference: str) -> np.ndarray:
    """The weighted residuals at the truth, at the generator's step (the channel delays fitted, starting
    at the generator's; the torque offsets profiled)."""
    cfg = FitConfig(device=("sliders.P3.stiffness_n_per_m",), participant=("shoulder.l0_m",), fit_offsets=True,
                    displacement_noise_m=NOISE_D, torque_noise_nm=NOISE_T, timestep_s=STEP_S, substeps=40,
                    drive_reference=reference)
    pb = problem.build_problem(trials, cfg, base=truth)
    return np.asarray(pb.evaluate(pb.u0)[2]).ravel()


def test_the_logged_reference_reproduces_the_generator_at_its_truth(ideal):
    trials, truth = ideal
    assert all(k in trials[0].columns for k in ("ref_R1_rad", "ref_R5_rad"))
    logged = _at_truth(trials, truth, "logged")
    measured = _at_truth(trials, truth, "measured")
    # in noise units (0.1 mm, 0.05 N*m): the generator's run, to the reference's spline and the log's
    # interpolation (measured: mean square 6e-6, largest 0.13)
    assert np.mean(logged ** 2) < 1e-4, np.mean(logged ** 2)
    assert np.max(np.abs(logged)) < 0.5
    # the feed-forward, from smoothed angles and low-passed torques, misses the ramps' corners (0.038, 7.5)
    assert np.mean(measured ** 2) > 100 * np.mean(logged ** 2)
    assert np.max(np.abs(measured)) > 2.0


def test_a_trial_without_its_logged_reference_is_refused_by_name(ideal, fit_sim, default_params):
    trials, _ = ideal
    tr = trials[0]
    cols = {k: v for k, v in tr.columns.items() if k != "ref_R3_rad"}
    with pytest.raises(FitError, match=rf"trial {tr.trial_id}: drive_reference = \"logged\" needs .* no ref_R3_rad; "
                                       r".* drive_reference = \"measured\""):
        prepare(dataclasses.replace(tr, columns=cols), fit_sim, 60.0, default_params, logged_reference=True)
    gap = dict(tr.columns)
    gap["ref_R2_rad"] = gap["ref_R2_rad"].copy()
    gap["ref_R2_rad"][7] = np.nan
    with pytest.raises(FitError, match=rf"trial {tr.trial_id}: the logged reference is not finite at row 7"):
        prepare(dataclasses.replace(tr, columns=gap), fit_sim, 60.0, default_params, logged_reference=True)
