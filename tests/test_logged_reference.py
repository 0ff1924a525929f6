"""The drives simulated from their logged reference (``drive_reference = "logged"``, ``fit/default.toml``).

A noise-free cohort (ideal sensors, exact measurements) at the generator's own step: at the generator's
truth, the fit's rollout from the logged reference ``ref_R*_rad`` with the drives' PD loop and friction
is the generator's run, so every residual is nil; the drives rebuilt from the measured angles and
torques (``drive_reference = "measured"``, the feed-forward) are not.  A trial without the logged
reference, or with a gap in it, is refused by name.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from coexos_id.data import cohort, datasets, population
from coexos_id.experiments import sensors
from coexos_id.identify import problem
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.prepare import prepare
from coexos_id.identify.residuals import to_physical, to_unconstrained

ROOT = Path(__file__).resolve().parent.parent
STEP_S = 0.00025                  # the generator's
SHORT = dict(protocol=(cohort.TrialPlan("I_p90", "I", plane_deg=90.0),
                       cohort.TrialPlan("IV_released", "IV", released=True)),
             speed_deg_s=60.0, settle_s=0.2, hold_s=0.3)


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    cfg = cohort.CohortConfig(participants=1, seed=5, timestep_s=STEP_S, sensors=sensors.SensorModel.ideal(),
                              measurement=population.MeasurementError.exact(), **SHORT)
    res = cohort.simulate_cohort(cfg, tmp_path_factory.mktemp("ideal"))
    return problem.raw_trials_from_dataset(datasets.load(res.dataset)), json.loads(res.truth.read_text())


def _at_truth(trials, truth, reference: str) -> np.ndarray:
    """The weighted residuals of ``fit/default.toml`` (at the generator's step) at the generator's truth."""
    recipe = FitConfig.load(ROOT / "fit" / "default.toml")
    device = recipe.device if reference == "logged" else tuple(n for n in recipe.device if not n.startswith("drives.*"))
    cfg = dataclasses.replace(recipe, timestep_s=STEP_S, substeps=round(recipe.timestep_s * recipe.substeps / STEP_S),
                              drive_reference=reference, device=device, prior_relative_std=0.0)
    pb = problem.build_problem(trials, cfg)
    dev = {n: e["value"] for n, e in truth["device"]["parameters"].items()}
    x = np.array(to_physical(pb.u0, pb.lo, pb.hi))
    for j, lab in enumerate(pb.layout.labels()):
        owner, name = lab.split("/", 1) if "/" in lab else (None, lab)
        if owner is None:
            x[j] = dev[name]
        elif name.startswith("offset."):
            delays = truth["trials"][owner]["delays_s"]
            x[j] = delays["draw_wire" if name == "offset.draw_wire_s" else "torque"]
        else:
            x[j] = truth["participants"][owner]["parameters"][name]["value"]
    n_data = len(pb.trials) * 8 * int(pb.batch.t_meas.shape[1])
    return np.asarray(pb.evaluate(np.array(to_unconstrained(x, pb.lo, pb.hi)))[0])[:n_data]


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
