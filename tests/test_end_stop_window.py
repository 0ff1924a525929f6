"""The recipe's ``end_stop_window_s``: samples around a slider's end-stop impact leave the cost.

At seed 2020's cohort optimum X (``benchmarks/cohort_fit/checkpoint_session20_seed2020_025.json``) P03's
slider P3 reaches its 120 mm end stop in Experiment II.  The impact makes the simulated R2 torque spike for
less than one 10 ms sample, and which phase of it a sample reads jumps with any parameter that moves P3:
a change of 1e-5 (unconstrained) in d0 raises the cost on both sides, by about 2-5 (fit/README.md, "The
cost's steps").  With the samples around the arrival that the measured d3 shows left out, the same change
is what a smooth cost gives: opposite signs, a small fraction of that.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import cohort_trial

from coexos_id.identify import problem
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.prepare import end_stop_arrivals

ROOT = Path(__file__).resolve().parents[1]
OPTIMUM = ROOT / "benchmarks" / "cohort_fit" / "checkpoint_session20_seed2020_025.json"
TRIAL = "P03_II_p90"
LO, HI = np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.12])


def test_arrivals_are_impacts_not_a_slider_resting_at_its_stop():
    rng = np.random.default_rng(0)
    m = 200
    d = np.zeros((m, 3))
    d[:, 0] = np.clip(-0.0016 * np.maximum(np.arange(m) - 100, 0), -0.0505, None)   # P1 down onto its lower stop
    d[:, 1] = 1e-4 * rng.standard_normal(m)                                            # P2 in the middle
    d[:, 2] = np.clip(0.0016 * np.maximum(np.arange(m) - 20, 0), 0.0, 0.1205)         # P3 from its lower stop up
    d[:, 2] += 1e-4 * rng.standard_normal(m)          # the noise of a slider resting at its stop is no arrival
    expected_p1 = int(np.flatnonzero(d[:, 0] < LO[0] + 1.5e-3)[0])
    expected_p3 = int(np.flatnonzero(d[:, 2] > HI[2] - 1.5e-3)[0])
    assert end_stop_arrivals(d, LO, HI) == sorted([expected_p1, expected_p3])
    d[expected_p3 - 5:, 2] = np.nan                   # a non-finite reading is never near a stop
    assert end_stop_arrivals(d, LO, HI) == [expected_p1]


def test_a_negative_window_is_refused_by_name(tmp_path):
    recipe = tmp_path / "recipe.toml"
    recipe.write_text("[fit]\nend_stop_window_s = -0.01\n")
    with pytest.raises(FitError, match=r"recipe.toml.*end_stop_window_s"):
        FitConfig.load(recipe)


@pytest.fixture(scope="module")
def trial(cohort_2020):
    """P03's Experiment II trial of seed 2020's cohort."""
    return cohort_trial(cohort_2020, TRIAL)


def cost_changes(trials, cfg: FitConfig, name: str, eps: float = 1e-5) -> tuple[float, float, int]:
    """The trial's cost at X moved by +eps and -eps in ``name``, less the cost at X; and the unweighted samples."""
    pb = problem.build_problem(trials, cfg)
    labels = pb.layout.labels()
    ck = json.loads(OPTIMUM.read_text())
    at = dict(zip(ck["labels"], ck["u"]))
    u = np.array([at[lab] for lab in labels])
    cost = lambda v: 0.5 * float(np.sum(pb.evaluate(v)[0] ** 2))
    c0, j = cost(u), labels.index(name)
    changes = []
    for s in (eps, -eps):
        v = u.copy()
        v[j] += s
        changes.append(cost(v) - c0)
    return changes[0], changes[1], int(np.sum(np.asarray(pb.batch.t_weight) == 0))


def test_the_window_takes_the_impacts_step_out_of_the_cost(trial):
    cfg = dataclasses.replace(FitConfig.load(ROOT / "fit" / "default.toml"), backend="native")
    plus, minus, unweighted_0 = cost_changes(trial, dataclasses.replace(cfg, end_stop_window_s=0.0),
                                             "P03/geometry.d0_m")
    assert min(plus, minus) > 0.5, (plus, minus)          # a step: up on both sides (4.9 / 1.7 when found)
    plus_w, minus_w, unweighted = cost_changes(trial, dataclasses.replace(cfg, end_stop_window_s=0.04),
                                               "P03/geometry.d0_m")
    assert plus_w * minus_w < 0 and max(abs(plus_w), abs(minus_w)) < 0.1, (plus_w, minus_w)
    # (10 ms: +5.0 / +1.7, 20 ms: -0.83 / -0.45, 30 ms: +0.048 / -0.039 when found: the spike's sample is two
    # after the arrival's here, and a trial's draw wires may lag its torques by up to 17 ms more)
    assert unweighted - unweighted_0 == 9 * 5        # one arrival: 9 samples of the five torques (and the 3 draw wires)
