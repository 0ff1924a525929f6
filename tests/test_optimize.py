"""The Levenberg-Marquardt step's trust region (``optimize.LMOptions.trusted_step``) and its pattern moves."""

import numpy as np

from coexos_id.identify import optimize


def linear_fall(J, r, du):
    return 0.5 * float(r @ r) - 0.5 * float(np.sum((r + J @ du) ** 2))


def test_the_trust_region_shortens_the_weak_direction_not_the_whole_step():
    """A well-determined unknown and a weak one (curvature 1e-6 of it) whose Gauss-Newton steps are
    1 and 1,000: scaled to the 0.5 box the step moves the first by 5e-4 and gains almost nothing;
    damped into the box it moves the first by the whole 0.5 and gains 0.375 of the first residual."""
    J = np.diag([1.0, 1e-3])
    r = np.array([-1.0, -1.0])
    opts = optimize.LMOptions(iterations=1, max_step=0.5)
    JtJ, g = J.T @ J, J.T @ r
    scaled = opts.clip(optimize.lm_solve(JtJ, g, 1e-9))
    damped = opts.trusted_step(JtJ, g, 1e-9)
    assert np.max(np.abs(damped)) <= 0.5 + 1e-12
    assert damped[0] > 0.49 and abs(damped[1]) < 0.01
    assert linear_fall(J, r, damped) > 100 * linear_fall(J, r, scaled)
    inside = optimize.LMOptions(iterations=1, max_step=5.0)      # a step inside the box is the plain one
    np.testing.assert_array_equal(inside.trusted_step(JtJ, g * 1e-3, 1e-2), optimize.lm_solve(JtJ, g * 1e-3, 1e-2))


def test_only_the_clipped_entries_are_damped():
    """``clipped``: the trust region holds the first entries (a shooting stage's parameters), not the rest."""
    J = np.diag([1.0, 1e-3, 1e-3])
    r = -np.ones(3)
    opts = optimize.LMOptions(iterations=1, max_step=0.5, clipped=2)
    du = opts.trusted_step(J.T @ J, J.T @ r, 1e-9)
    assert np.max(np.abs(du[:2])) <= 0.5 + 1e-12
    assert abs(du[2]) > 100                                      # the state entry keeps its Gauss-Newton step


def _count_jacobians(residual, jacobian, u0, pattern_moves, max_step):
    calls = {"J": 0}

    def evaluate(u, with_jacobian):
        calls["J"] += bool(with_jacobian)
        return residual(u), (jacobian(u) if with_jacobian else None), None
    r, J, _ = evaluate(u0, True)
    st = optimize.levenberg_marquardt(evaluate, u0, r, J, None, optimize.LMOptions(
        500, max_step=max_step, tolerance=1e-12, pattern_moves=pattern_moves))
    return st, calls["J"]


def test_pattern_moves_cross_a_valley_that_the_trust_region_crawls_along():
    """A narrow straight valley (curvature 2,500 across it, 1 along it) to u = (20, 20) from 0, with a
    0.5 trust region: the damped steps crawl 0.5 an iteration (44 Jacobians); pattern moves along every
    two steps' sum double along the valley.  Rosenbrock's curved valley with a 0.1 box: fewer too.
    Both end at the same optimum."""
    valley = (lambda u: np.array([u[0] - 20.0, 50.0 * (u[1] - u[0])]),
              lambda u: np.array([[1.0, 0.0], [-50.0, 50.0]]), np.zeros(2), 0.5)
    rosenbrock = (lambda u: np.array([10 * (u[1] - u[0] ** 2), 1 - u[0]]),
                  lambda u: np.array([[-20 * u[0], 10.0], [-1.0, 0.0]]), np.array([-1.2, 1.0]), 0.1)
    counts = {}
    for name, (res, jac, u0, box), optimum in (("valley", valley, [20.0, 20.0]), ("rosenbrock", rosenbrock, [1.0, 1.0])):
        plain, n_plain = _count_jacobians(res, jac, u0, 0, box)
        moved, n_moved = _count_jacobians(res, jac, u0, 2, box)
        np.testing.assert_allclose(plain.u, optimum, atol=1e-6)
        np.testing.assert_allclose(moved.u, optimum, atol=1e-6)
        assert moved.n_pattern > 0 and plain.n_pattern == 0
        counts[name] = (n_moved, n_plain)
    assert counts["valley"][0] * 3 < counts["valley"][1], counts         # 13 against 44
    assert counts["rosenbrock"][0] < 0.7 * counts["rosenbrock"][1], counts   # 19 against 31


def test_a_pattern_move_never_raises_the_cost():
    """At the optimum no multiple of any direction lowers the cost: the point comes back unchanged."""
    evaluate = lambda u, jacobian: (np.array([u[0] - 1.0, 3.0 * u[1]]), None, None)
    u = np.array([1.0, 0.0])
    r = evaluate(u, False)[0]
    u_p, r_p, cost_p, t = optimize.pattern_move(evaluate, u, r, 0.0, np.array([0.3, -0.2]))
    assert t == 0 and cost_p == 0.0 and np.array_equal(u_p, u)


def test_steps_that_repeat_the_refused_one_are_not_tries():
    """After a run of accepted steps lambda sits at its floor; where the next Gauss-Newton step overshoots,
    the damped steps differ from it only once lambda reaches the curvature's scale.  r = atan(10 u) from
    u = 1: the undamped step lands at -13.8 (a higher cost) and only lambda > 6.4 helps, 17 raisings
    away from 1e-9.  Counting the raisings that repeat the refused step as tries stopped the fit there,
    "converged", one step evaluated; counted by the steps it evaluates, the loop goes on to the optimum
    u = 0 within its 10 tries an iteration.  A caller's lambda of 0 starts at the floor."""
    evaluated = []

    def evaluate(u, with_jacobian):
        evaluated.append(float(u[0]))
        return np.arctan(10 * u), (np.diag(10 / (1 + 100 * u ** 2)) if with_jacobian else None), None
    u0 = np.array([1.0])
    r, J, _ = evaluate(u0, True)
    st = optimize.levenberg_marquardt(evaluate, u0, r, J, None, optimize.LMOptions(50, tolerance=1e-12), lam=1e-9)
    assert len(st.history) > 1 and st.history[1] < st.history[0], st.stop     # the first iteration found a step
    assert abs(st.u[0]) < 1e-6 and st.converged
    tries = next(k for k, u in enumerate(evaluated[1:], 1) if abs(u) < 1)     # the first iteration's
    assert tries <= 10 and len(set(evaluated[1:tries + 1])) == tries        # every evaluation a distinct step
    st0 = optimize.levenberg_marquardt(evaluate, u0, r, J, None, optimize.LMOptions(50, tolerance=1e-12), lam=0.0)
    assert abs(st0.u[0]) < 1e-6 and st0.converged
