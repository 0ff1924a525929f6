"""Profile-likelihood intervals (``identify/profile.py``).

The maths on objectives whose profile is known: a linear model gives back the linear interval (the
threshold's calibration, also for a block with the rest held), a nonlinear one the exact
likelihood-ratio interval, a bounded one an open end.  Then on a fit: a participant's block objective
is the rows and columns of the whole one, and a profile end is checked by an independent fit with
the parameter held there.
"""

import dataclasses

import numpy as np
import pytest
from scipy import optimize as sp_optimize

from coexos_id.experiments import protocol
from coexos_id.experiments import simulate as experiments
from coexos_id.identify import optimize, problem, profile, report
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.residuals import to_physical
from coexos_id.identify.results import results_document
from coexos_id.identify.run import run_fit
from coexos_id.model import params
from coexos_id.physics import backend
from coexos_id.physics.forces import default_sim_config
from coexos_id.physics.sim import Simulator

Z = profile.Z95
LM = optimize.LMOptions(iterations=50, lambda0=1e-2, tolerance=1e-12)


def _side_ends(evaluate, v_hat, k, sd, H):
    r = evaluate(v_hat, False)[0]
    c0 = 0.5 * float(r @ r)
    D = profile.threshold(sd, H, k)
    return [profile.profile_side(evaluate, v_hat, k, s, Z * sd, D, c0, H, LM) for s in (-1.0, 1.0)]


def _linear(A, b):
    return lambda v, jac: (A @ v - b, A if jac else None)


def test_a_linear_model_gives_back_the_linear_interval_also_with_the_rest_held():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 3)) @ np.array([[1.0, 0.8, 0.0], [0.0, 0.6, 0.5], [0.0, 0.0, 0.3]])  # correlated
    b = rng.normal(size=40)
    v_hat = np.linalg.lstsq(A, b, rcond=None)[0]
    H = A.T @ A
    sd = np.sqrt(np.diag(np.linalg.inv(H)))
    for k in range(3):
        lo, hi = _side_ends(_linear(A, b), v_hat, k, sd[k], H)
        assert lo.end == pytest.approx(-Z * sd[k], rel=1e-6) and hi.end == pytest.approx(Z * sd[k], rel=1e-6)
        assert lo.refits == hi.refits == 1 and not (lo.open or hi.open)
    # A block of entries 0, 1 with entry 2 held ("the device"): the reported sd is the whole problem's,
    # the threshold is calibrated on the block's H, and the profile reaches the whole problem's interval.
    held = v_hat[2]
    block = lambda v, jac: (A[:, :2] @ v + A[:, 2] * held - b, A[:, :2] if jac else None)
    Hb = A[:, :2].T @ A[:, :2]
    for k in range(2):
        lo, hi = _side_ends(block, v_hat[:2], k, sd[k], Hb)
        assert hi.end == pytest.approx(Z * sd[k], rel=1e-6) and lo.end == pytest.approx(-Z * sd[k], rel=1e-6)
        assert Z * np.sqrt(np.linalg.inv(Hb)[k, k]) < 0.95 * Z * sd[k]   # the block alone would be narrower


def test_a_curved_valley_gives_the_exact_likelihood_ratio_interval():
    """y1 = v0 v1 and y2 = v1: v0 trades with v1 along a hyperbola.  The profile's ends against the
    likelihood ratio's by brute force (scipy), and against the linear interval, which they are not."""
    s1, s2 = 0.1, 0.4

    def evaluate(v, jac):
        r = np.array([(v[0] * v[1] - 1.0) / s1, (v[1] - 1.0) / s2])
        J = np.array([[v[1] / s1, v[0] / s1], [0.0, 1.0 / s2]]) if jac else None
        return r, J

    v_hat = np.array([1.0, 1.0])           # both residuals zero
    J = evaluate(v_hat, True)[1]
    H = J.T @ J
    sd = np.sqrt(np.linalg.inv(H)[0, 0])   # Gauss-Newton, s^2 = 1: D = z^2 / 2
    lo, hi = _side_ends(evaluate, v_hat, 0, sd, H)

    def rise(v0):
        best = sp_optimize.minimize_scalar(lambda v1: 0.5 * np.sum(evaluate(np.array([v0, v1]), False)[0] ** 2),
                                           bounds=(0.01, 5.0), method="bounded", options={"xatol": 1e-10})
        return best.fun - 0.5 * Z * Z
    exact_hi = sp_optimize.brentq(rise, 1.0 + 1e-6, 5.0) - 1.0
    exact_lo = sp_optimize.brentq(rise, 0.05, 1.0 - 1e-6) - 1.0
    w = Z * sd
    print("linear +-", w, "exact", exact_lo, exact_hi, "profile", lo.end, hi.end, "refits", lo.refits, hi.refits)
    assert exact_hi > 3 * w and -exact_lo < 0.7 * w             # far from the linear interval, and lopsided
    for end, exact in ((lo.end, exact_lo), (hi.end, exact_hi)):
        # the end's rise of the exact profile within 6 % of the threshold (TOLERANCE), and so its place
        assert abs(rise(1.0 + end) / (0.5 * Z * Z)) < 0.06
        assert end == pytest.approx(exact, rel=0.15)
    assert not (lo.open or hi.open) and lo.refits + hi.refits <= 12


def test_a_bound_the_data_cannot_reject_is_an_open_end():
    """y = atan(v) with y = 1.2 +- 0.3: atan stays below pi/2 < 1.2 + 1.96 x 0.3, so no v above the
    estimate is rejected."""
    evaluate = lambda v, jac: (np.array([(np.arctan(v[0]) - 1.2) / 0.3]),
                               np.array([[1.0 / (1.0 + v[0] ** 2) / 0.3]]) if jac else None)
    v_hat = np.array([np.tan(1.2)])
    J = evaluate(v_hat, True)[1]
    H = J.T @ J
    lo, hi = _side_ends(evaluate, v_hat, 0, float(np.sqrt(1.0 / H[0, 0])), H)
    assert hi.open and not lo.open
    assert lo.end == pytest.approx(np.tan(1.2 - Z * 0.3) - v_hat[0], rel=0.05)


def test_a_diverged_simulation_a_steep_wall_and_a_levelling_profile():
    """Where the simulation diverges beyond +0.15 the end is found short of it, not at the estimate; a
    wall the regula falsi would creep along gives an end on its outer side (conservative); a profile
    that levels off below the threshold is open, not cut short where the points ran out."""
    def diverging(v, jac):
        r = np.array([v[0] / 0.1, v[1] / 0.1]) * (np.nan if v[0] > 0.15 else 1.0)
        return r, (np.eye(2) * 10.0 if jac else None)
    lo, hi = _side_ends(diverging, np.zeros(2), 0, 0.1, np.eye(2) * 100.0)
    assert lo.end == pytest.approx(-Z * 0.1, rel=1e-6)
    assert 0.14 < hi.end <= 0.2 and not hi.open and any(rise is None for _, rise in hi.points)

    def wall(v, jac):
        d = v[0]
        r = np.array([2 * d + 1e4 * max(abs(d) - 0.3, 0.0) ** 2])
        return r, (np.array([[2 + (2e4 * (abs(d) - 0.3) * np.sign(d) if abs(d) > 0.3 else 0.0)]]) if jac else None)
    _, hi = _side_ends(wall, np.zeros(1), 0, 0.5, np.array([[4.0]]))
    D = 0.5 * Z * Z * 0.25 * 4.0
    exact = sp_optimize.brentq(lambda d: 0.5 * wall(np.array([d]), False)[0][0] ** 2 - D, 0.3, 1.0)
    assert exact <= hi.end < exact + 0.05 * Z * 0.5

    top = np.sqrt(0.92) * Z            # the rise levels off at 0.92 of the threshold z^2 / 2
    level = lambda v, jac: (np.array([top * np.tanh(v[0] / (0.1 * top))]),
                            np.array([[(1 - np.tanh(v[0] / (0.1 * top)) ** 2) / 0.1]]) if jac else None)
    _, hi = _side_ends(level, np.zeros(1), 0, 0.1, np.array([[100.0]]))
    assert hi.open and hi.converged and hi.end == pytest.approx(profile.WIDEST * Z * 0.1)


# ---------------------------------------------------------------------------
# On a fit

NOISE_D, NOISE_T = 1e-4, 0.05


def _trial(fit_sim, pid, experiment, d0_shift, seed):
    flat = params.to_flat(params.default_params())
    flat["geometry.d0_m"] += d0_shift
    spec = protocol.experiment(experiment, speed_deg_s=60.0, settle_s=0.2, hold_s=0.3)
    q, qd, _ = protocol.reference(spec, fit_sim.dt)
    traj = backend.rollout(fit_sim, params.from_flat(flat), spec.condition(), q, qd, default_sim_config(), "native")
    cols = experiments.trial_columns(fit_sim, traj)
    rng = np.random.default_rng(seed)
    for c in ("d1_m", "d2_m", "d3_m"):
        cols[c] = cols[c] + rng.normal(0, NOISE_D, cols[c].shape)
    for j in range(1, 6):
        cols[f"torque_R{j}_nm"] = cols[f"torque_R{j}_nm"] + rng.normal(0, NOISE_T, cols["time_s"].shape)
    cond = spec.condition()
    return problem.RawTrial(f"{pid}_{experiment}", pid, cols, np.asarray(cond.lock), np.asarray(cond.strapped),
                            experiment)


@pytest.fixture(scope="module")
def half_ms_sim():
    """0.5 ms: at the 1 ms of ``fit_sim`` this problem's cost is rough at the scale of the profile (a point
    of the profile 1.4 below the fit's optimum, which no damped step had found)."""
    return Simulator(substeps=20, timestep=0.0005)


@pytest.fixture(scope="module")
def two_people(half_ms_sim):
    """Experiment I of two participants whose d0 is 1.5 mm above and 1 mm below the measured set-up; the
    device's P3 spring and the participants' l0 and d0 (measured, 2 mm) fitted, delays fitted; the profiles of
    p02's d0, both l0 and the spring."""
    trials = [_trial(half_ms_sim, "p01", "I", 0.0015, 5), _trial(half_ms_sim, "p02", "I", -0.001, 6)]
    cfg = FitConfig(device=("sliders.P3.stiffness_n_per_m",), participant=("shoulder.l0_m",), fit_offsets=True,
                    torque_offsets=False, displacement_noise_m=NOISE_D, torque_noise_nm=NOISE_T, timestep_s=0.0005,
                    substeps=20, max_iterations=20, jacobian="fd", backend="native", intervals="gauss-newton",
                    measured=(("geometry.d0_m", 0.002),),
                    profile=("p02/geometry.d0_m", "shoulder.l0_m", "sliders.P3.stiffness_n_per_m"))
    return trials, cfg


def test_a_participants_block_is_the_rows_and_columns_of_the_whole_objective(two_people, half_ms_sim):
    trials, cfg = two_people
    pb = problem.build_problem(trials, cfg, sim=half_ms_sim)
    u = pb.u0 + 0.01
    r, J, _ = pb.evaluate(u, "recipe")
    for pid in ("p01", "p02"):
        block = profile.participant_block(pb.layout, pid)
        labels = [pb.layout.labels()[j] for j in block.free]
        assert all(lab.startswith(pid) for lab in labels) and len(labels) == 2 + 2     # l0, d0, two delays
        rb, Jb = pb.evaluate_block(u, block.trials, block.free, True)
        rows = profile.block_rows(pb, block)
        np.testing.assert_allclose(rb, r[rows], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Jb, J[rows][:, block.free], rtol=1e-9, atol=1e-9)
    assert profile.selected(("shoulder.*",), pb.layout) == [pb.layout.labels().index("p01/shoulder.l0_m"),
                                                            pb.layout.labels().index("p02/shoulder.l0_m")]
    with pytest.raises(FitError, match="profile: 'arm.hand_mass_kg' names no fitted parameter"):
        problem.build_problem(trials, dataclasses.replace(cfg, profile=("arm.hand_mass_kg",)), sim=half_ms_sim)
    with pytest.raises(FitError, match="names only channel offsets, which are not profiled"):
        problem.build_problem(trials, dataclasses.replace(cfg, profile=("offset.*",)), sim=half_ms_sim)


def test_a_profile_end_is_where_a_fit_with_the_parameter_held_there_costs_the_threshold_more(two_people, half_ms_sim,
                                                                                              tmp_path):
    """The fit's profile of p02's d0, checked from outside: p02's trial fitted with d0 held at the profile's
    upper end (its prior term added by hand) costs the threshold more than at the optimum."""
    trials, cfg = two_people
    res = run_fit(trials, cfg, progress=False, sim=half_ms_sim)
    rec = res.uncertainty["profile"]
    labels = res.layout.labels()
    assert set(rec) == {"p02/geometry.d0_m", "p01/shoulder.l0_m", "p02/shoulder.l0_m",
                        "sliders.P3.stiffness_n_per_m"}       # the device's: its block is the whole problem
    for lab, e in rec.items():
        j = labels.index(lab)
        print(lab, e["estimate"], "profile", e["profile"], "linear", e["linear"], "refits", e["refits"])
        assert [res.ci95[0][j], res.ci95[1][j]] == e["profile"] and not any(e["open"]) and all(e["converged"])
        assert e["profile"][0] < e["estimate"] < e["profile"][1]
        lin = np.subtract(e["linear"], e["estimate"])
        prof = np.subtract(e["profile"], e["estimate"])
        np.testing.assert_allclose(prof, lin, rtol=0.25)       # a nearly linear problem: close to the linear one
        assert "lower_cost_found" not in e
    doc = results_document(res, cfg)           # params.json: the profile's interval, the linear one beside it
    e = doc["participants"]["p02"]["geometry.d0_m"]
    assert e["ci95_method"] == "profile likelihood" and e["ci95"] == rec["p02/geometry.d0_m"]["profile"]
    assert e["ci95_linear"] == rec["p02/geometry.d0_m"]["linear"] and e["ci95_open"] == [False, False]
    assert "ci95_method" not in doc["participants"]["p01"]["geometry.d0_m"]
    page = report.write_report(res, cfg, tmp_path / "report").read_text()
    assert page.count("profile likelihood; linear [") == 4         # the report names the profiled rows
    # From outside: p02 alone, d0 held at the profile's upper end (not fitted: the manifest's value is moved
    # there), the device held at the fit's P3 spring.
    e = rec["p02/geometry.d0_m"]
    x = dict(zip(labels, res.x))
    base = params.to_flat(params.default_params())
    base["sliders.P3.stiffness_n_per_m"] = x["sliders.P3.stiffness_n_per_m"]
    p02 = dataclasses.replace(trials[1], base=params.from_flat({**base, "geometry.d0_m": e["profile"][1]}))
    held = run_fit([p02], dataclasses.replace(cfg, device=(), measured=(), profile=(), max_iterations=30),
                   base=params.from_flat(base), progress=False, sim=half_ms_sim)
    prior_term = 0.5 * ((e["profile"][1] - base["geometry.d0_m"]) / 0.002) ** 2
    pb = problem.build_problem(trials, cfg, sim=half_ms_sim)
    block = profile.participant_block(pb.layout, "p02")
    rb = pb.evaluate_block(res.u, block.trials, block.free)[0]
    rise = held.cost_history[-1] + prior_term - 0.5 * float(rb @ rb)
    # and one point of the profile asked for there (profile_point, what benchmarks/cohort_fit/profile_run.py --at runs)
    j = res.layout.labels().index("p02/geometry.d0_m")
    options = optimize.LMOptions(iterations=cfg.profile_iterations, lambda0=cfg.lambda0, tolerance=cfg.tolerance)
    point, end, _ = profile.profile_point(pb, res.u, j, e["profile"][1], options)
    print("threshold", e["threshold"], "rise of the independent fit", rise, "profile_point", point)
    assert rise == pytest.approx(e["threshold"], rel=0.15) and point == pytest.approx(rise, rel=0.05)
    assert end is not None
    np.testing.assert_allclose(np.asarray(to_physical(end, pb.lo, pb.hi))[j], e["profile"][1], rtol=1e-9)
