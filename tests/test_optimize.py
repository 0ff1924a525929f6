"""The Levenberg-Marquardt step's trust region (``optimize.LMOptions.trusted_step``)."""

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
