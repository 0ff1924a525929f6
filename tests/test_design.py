"""Excitation design: the information of a trial, the search, and ``coexos-id design`` end to end.

Physical checks: a trial that does not strap the forearm tells nothing about the forearm cuff; humeral
rotation informs the cuff's torsion more than an elevation cycle does; information adds over trials.
The search is checked against brute force.  The command is run on a small library at a 1 ms step.
"""

import itertools
import json

import numpy as np
import pytest

from coexos_id.cli.main import main
from coexos_id.design import candidates, information, search
from coexos_id.design import prior as dprior
from coexos_id.design.run import DesignError, design_session, prior_draws
from coexos_id.experiments import session_plan
from coexos_id.identify.config import PARTICIPANT_PREFIXES, FitConfig, select_names
from coexos_id.physics.sim import Simulator

RECIPE = FitConfig(participant=("tissue.upper_arm.elastic_n_per_m", "tissue.upper_arm.torsion_nm_per_rad",
                                "tissue.upper_arm.rotational_damping_nm_s_per_rad",
                                "tissue.forearm.radial_stiffness_n_per_m", "shoulder.l0_m"),
                   fit_offsets=True, drive_feedforward=True, timestep_s=0.001, substeps=10,
                   displacement_noise_m=1e-4, torque_noise_nm=0.05)
NAMES = RECIPE.participant


@pytest.fixture(scope="module")
def infos():
    """The information of three candidates (upper arm only: a cycle and a twist; both cuffs: a cycle)."""
    lib = {t.id: t for t in candidates.library(speeds=(30.0,), peaks=(90.0,), kinds=("cycle", "twist"))}
    trials = [lib["II-cycle-30-90"], lib["II-twist-30-90"], lib["III-cycle-30-90"]]
    p, _ = dprior.population_prior(NAMES)
    sim = Simulator("right", "male", RECIPE.substeps, timestep=RECIPE.timestep_s)
    return trials, information.trial_information(trials, p, RECIPE, sim)


def test_information_is_physical(infos):
    trials, F = infos
    fa = NAMES.index("tissue.forearm.radial_stiffness_n_per_m")
    torsion = NAMES.index("tissue.upper_arm.torsion_nm_per_rad")
    for f in F:
        assert np.allclose(f, f.T) and np.linalg.eigvalsh(f).min() > -1e-6 * np.abs(f).max()
    # The forearm is strapped only in III: nothing else tells anything about its cuff.
    assert F[0][fa, fa] == 0.0 and F[1][fa, fa] == 0.0
    assert F[2][fa, fa] > 0.0
    # Humeral rotation twists the upper-arm cuff; an elevation cycle barely does.
    assert F[1][torsion, torsion] > 10 * F[0][torsion, torsion]


def test_prediction_adds_trials_and_prior(infos):
    _, F = infos
    P = np.full(len(NAMES), 4.0)
    one = information.predict([F[0]], P, NAMES)
    both = information.predict([F[0], F[1]], P, NAMES)
    assert np.all(both.relative_sd <= one.relative_sd + 1e-12)
    assert np.all(one.relative_sd <= 0.5 + 1e-12)            # never wider than the prior (sd 1/sqrt(4))
    np.testing.assert_allclose(np.linalg.inv(both.covariance), np.diag(P) + F[0] + F[1], rtol=1e-8, atol=1e-8)
    assert one.weak_directions(count=1)[0]["relative_sd"] == pytest.approx(np.sqrt(np.linalg.eigvalsh(one.covariance).max()))


def test_schur_is_the_profiled_information():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(50, 5))
    A = J.T @ J
    F = information.schur(A, 3)
    # The information of the first three with the last two profiled: inverse of the covariance block.
    np.testing.assert_allclose(F, np.linalg.inv(np.linalg.inv(A)[:3, :3]), rtol=1e-10)


@pytest.mark.parametrize("objective", information.CRITERIA)
def test_search_finds_the_best_subset(objective):
    rng = np.random.default_rng({"D": 1, "A": 2, "E": 3}[objective])
    n, k = 4, 8
    infos = [[(lambda J: J.T @ J)(rng.normal(size=(3, n)) * rng.uniform(0.2, 3.0, n)) for _ in range(k)]
             for _ in range(2)]
    dur = rng.uniform(5.0, 15.0, k)
    P = np.full(n, 1.0)
    budget = 30.0
    best = min((sel for r in range(k + 1) for sel in itertools.combinations(range(k), r)
                if dur[list(sel)].sum() <= budget),
               key=lambda sel: search.expected_criterion(infos, P, list(sel), objective))
    got = search.choose(infos, dur, budget, P, objective)
    assert dur[got].sum() <= budget
    best_value = search.expected_criterion(infos, P, list(best), objective)
    assert search.expected_criterion(infos, P, got, objective) <= best_value + 0.02 * abs(best_value)


def test_criteria():
    F = np.diag([4.0, 1.0, 0.25])
    assert information.criterion(F, "D") == pytest.approx(-np.log(1.0))
    assert information.criterion(F, "A") == pytest.approx((0.25 + 1 + 4) / 3)
    assert information.criterion(F, "E") == pytest.approx(4.0)


def test_prior_draws_stay_in_bounds_and_spread():
    names = select_names(("tissue.upper_arm.*", "shoulder.l0_m"), PARTICIPANT_PREFIXES, "participant")
    p, std = dprior.population_prior(names)
    draws = prior_draws(p, std, names, 40, seed=5)
    from coexos_id.model import params
    vals = np.array([[params.to_flat(d)[n] for n in names] for d in draws[1:]])
    mean = np.array([params.to_flat(p)[n] for n in names])
    rel = np.std(np.log(vals / mean), axis=0)
    expected = np.array([std[n] / m for n, m in zip(names, mean)])
    np.testing.assert_allclose(rel, expected, rtol=0.35)


def test_design_refuses_what_it_cannot_do():
    p, std = dprior.population_prior(NAMES)
    with pytest.raises(DesignError, match="forearm strapped"):
        design_session(p, std, RECIPE, library=candidates.library(conditions=("I",), kinds=("elbow",)))
    with pytest.raises(DesignError, match="spread"):
        design_session(p, {}, RECIPE, library=candidates.library(conditions=("II",), kinds=("cycle",)))


def test_design_command_end_to_end(tmp_path, capsys):
    recipe = tmp_path / "recipe.toml"
    recipe.write_text('[fit]\nparticipant = ["tissue.upper_arm.elastic_n_per_m", '
                      '"tissue.upper_arm.torsion_nm_per_rad", "shoulder.l0_m"]\n'
                      "fit_offsets = true\ntimestep_s = 0.001\nsubsteps = 10\n")
    out = tmp_path / "s.toml"
    argv = ["design", "--prior", "population", "--budget-s", "20", "--out", str(out), "--config", str(recipe),
            "--blocks", "cycle,twist", "--conditions", "II", "--draws", "1"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "session:" in text and "predicted 95 % width" in text
    s = session_plan.load_session(out)
    assert 0 < s.duration_s <= 20.0 + 1e-9
    assert s.design["objective"] == "A"
    doc = json.loads((tmp_path / "s_design" / "design.json").read_text())
    assert doc["criterion"]["designed"] <= doc["criterion"]["paper_protocol"]
    assert {p["name"] for p in doc["parameters"]} == {"tissue.upper_arm.elastic_n_per_m",
                                                      "tissue.upper_arm.torsion_nm_per_rad", "shoulder.l0_m"}
    for f in ("report.md", "trajectory.png", "widths.png"):
        assert (tmp_path / "s_design" / f).stat().st_size > 0
    # The controller's own check accepts every designed trial.
    from coexos_id.control import task_check
    from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
    prof = load_profile(DEFAULT_PROFILE)
    assert all(task_check.task_problems(prof, t) == [] for t in s.trials)
    # Nothing is replaced without --overwrite; a bad list is one line, no traceback.
    assert main(argv) == 2
    assert "exists" in capsys.readouterr().err
    assert main(argv[:-4] + ["--blocks", "hop", "--overwrite"]) == 2
    assert "--blocks 'hop'" in capsys.readouterr().err


def test_step_sensitivity_flags_information_that_moves_with_the_step():
    F = np.diag([4.0, 1.0, 0.0])
    assert information.step_sensitivity(F, F) == pytest.approx(1.0)
    # sqrt-information of one parameter 3x larger at the smaller step; the uninformed one is ignored
    assert information.step_sensitivity(F, np.diag([36.0, 1.0, 0.0])) == pytest.approx(3.0)
    assert information.step_sensitivity(np.diag([36.0, 1.0, 0.0]), F) == pytest.approx(3.0)
