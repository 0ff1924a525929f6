"""The cohort recipe's step (``fit/default.toml``) gives a cost that a Gauss-Newton fit can descend.

Seed 2020's cohort fit at 0.5 ms stopped, "no step lowers the cost", 72 above the point a fit from the
truth reached (benchmarks/cohort_fit/README.md, session 20).  Its stopping point is
``benchmarks/cohort_fit/checkpoint_session20_seed2020_stall.json``.  There, P01's Experiment III trial
carries a one-sample spike of the simulated R2 torque (3.86 s, 0.57 N*m) that a change of 0.005-0.01
(unconstrained units) in an unrelated parameter turns off: the 0.5 ms cost along such a line jumps by
about 60 between neighbours, so central differences and every damped step see a different cost.  At the
recipe's step the same lines are smooth: a cubic through nine points holds them within 2 (a Delta chi^2 of 4).
The trial's cost here is its weighted residuals and the recipe's prior rows, as the fit's objective.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import cohort_trial

from coexos_id.identify import problem
from coexos_id.identify.config import FitConfig

ROOT = Path(__file__).resolve().parents[1]
STALL = ROOT / "benchmarks" / "cohort_fit" / "checkpoint_session20_seed2020_stall.json"
TRIAL = "P01_III_a120"
LINES = ("P01/tissue.forearm.viscous_n_s_per_m", "sliders.P4.coulomb_n")
OFFSETS = np.linspace(-0.01, 0.01, 9)      # unconstrained units; the fit's central differences take 0.01


@pytest.fixture(scope="module")
def trial(cohort_2020):
    """P01's Experiment III trial of seed 2020's cohort."""
    return cohort_trial(cohort_2020, TRIAL)


def line_roughness(trials, cfg: FitConfig) -> dict[str, float]:
    """For each of ``LINES``: the largest distance of the trial's cost from a cubic through it, along the
    line through the stalled point."""
    pb = problem.build_problem(trials, cfg)
    labels = pb.layout.labels()
    ck = json.loads(STALL.read_text())
    stalled = dict(zip(ck["labels"], ck["u"]))
    assert set(labels) <= set(stalled)
    u = np.array([stalled[lab] for lab in labels])
    out = {}
    for name in LINES:
        j = labels.index(name)
        cost = []
        for t in OFFSETS:
            v = u.copy()
            v[j] += t
            cost.append(0.5 * float(np.sum(pb.evaluate(v)[0] ** 2)))
        fit = np.polyval(np.polyfit(OFFSETS, cost, 3), OFFSETS)
        out[name] = float(np.max(np.abs(np.array(cost) - fit)))
    return out


def test_the_cohort_recipe_step_gives_a_smooth_cost_where_half_its_resolution_did_not(trial):
    cfg = dataclasses.replace(FitConfig.load(ROOT / "fit" / "default.toml"), backend="native")
    rough = line_roughness(trial, cfg)
    assert max(rough.values()) < 2.0, (cfg.timestep_s, rough)
    # the point is still the one that stalled: at 0.5 ms its lines jump (17.1 and 47.5 when it was found)
    coarse = line_roughness(trial, dataclasses.replace(cfg, timestep_s=0.0005, substeps=20))
    assert max(coarse.values()) > 10.0, coarse
