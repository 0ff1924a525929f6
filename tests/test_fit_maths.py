"""The fit's mathematics on problems with known answers: optimisers, interval estimators, bound transforms.

No simulation: each test builds its least-squares problem in closed form (split out of ``test_fit.py``).
"""

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coexos_id.identify import optimize, residuals, uncertainty
from coexos_id.identify.config import DEVICE_PREFIXES, PARTICIPANT_PREFIXES, FitConfig
from coexos_id.model import params


def test_optax_minimiser_finds_the_least_squares_solution():
    """The optax path (``optimizer = "adam"``) on an ill-conditioned linear least-squares problem.

    It reaches ``lstsq``'s solution, keeps the best point when the model diverges (NaN), and stops
    once the best cost has not fallen by ``tolerance`` for ``OPTAX_PATIENCE`` iterations.
    """
    rng = np.random.default_rng(5)
    A = rng.normal(size=(40, 3)) * np.array([10.0, 1.0, 0.1])        # condition number ~100
    b = A @ np.array([0.3, -0.7, 1.2]) + rng.normal(0, 0.01, 40)
    want = np.linalg.lstsq(A, b, rcond=None)[0]

    class Linear:
        layout = residuals.FitLayout((), (), (), (), (), ())
        calls = 0
        nan_at = None

        def evaluate(self, u, jacobian=None):
            self.calls += 1
            r = A @ u - b
            if self.nan_at is not None and self.calls >= self.nan_at:
                r = r * np.nan
            return r, A.copy(), r[None]

    cfg = FitConfig(optimizer="adam", learning_rate=0.05, max_iterations=3000, tolerance=1e-12)
    pb = Linear()
    u0 = np.zeros(3)
    r0, J0, rt0 = pb.evaluate(u0)
    minimize = lambda pb, r0, J0, rt0: optimize.optax_minimize(
        lambda u, jacobian: pb.evaluate(u), u0, r0, J0, rt0, optimizer=cfg.optimizer,
        learning_rate=cfg.learning_rate, iterations=cfg.max_iterations, tolerance=cfg.tolerance,
        history=[0.5 * r0 @ r0])
    st = minimize(pb, r0, J0, rt0)
    u, r, history = st.u, st.r, st.history
    np.testing.assert_allclose(u, want, atol=1e-3)
    assert st.converged and st.iterations < cfg.max_iterations  # stopped by the patience rule
    assert 0.5 * float(r @ r) == pytest.approx(min(history))     # the best point, not the last
    pb = Linear()
    pb.nan_at = 30
    st = minimize(pb, r0, J0, rt0)
    u, r = st.u, st.r
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(r))     # diverged at call 30: the best point stays
    assert 0.5 * float(r @ r) < 0.5 * float(r0 @ r0)


def test_levenberg_marquardt_guards_exploding_jacobians():
    """The fit's loop (also the consider refits') on Rosenbrock's residuals, ``r = (10 (u1 - u0^2), 1 - u0)``.

    With true Jacobians it reaches (1, 1) and stops by the tolerance (a Python bool: it goes into the
    results' JSON).  With exact Jacobians that explode after the first (a stick-slip tangent, x 1e4)
    the guard replaces them by central differences and reaches (1, 1) too; without the guard
    (``fd_step = 0``) the same loop stalls.
    """
    class Rosenbrock:
        def __init__(self, explode):
            self.explode, self.jacobian_mode, self.calls = explode, "vmap", 0

        def evaluate(self, u, jacobian=None):
            r = np.array([10.0 * (u[1] - u[0] ** 2), 1.0 - u[0]])
            J = np.array([[-20.0 * u[0], 10.0], [-1.0, 0.0]])
            if jacobian == "recipe":
                self.calls += 1
                if self.explode and self.calls > 1:
                    J = J * 1e4
            return r, J, r[None]

    u0 = np.array([-1.2, 1.0])
    for explode, fd_step, reaches in ((False, 1e-2, True), (True, 1e-2, True), (True, 0.0, False)):
        pb = Rosenbrock(explode)
        cfg = FitConfig(tolerance=1e-12, fd_step=fd_step, max_step=0.0)
        r0, J0, rt0 = pb.evaluate(u0, "recipe")
        st = optimize.fit_levenberg_marquardt(pb, cfg, u0, r0, J0, rt0, iterations=100)
        print("explode", explode, "fd_step", fd_step, "u", st.u, "iterations", st.iterations, "fd", st.n_fd)
        assert type(st.converged) is bool and st.history == sorted(st.history, reverse=True)
        assert np.allclose(st.u, 1.0, atol=1e-4) == reaches
        assert (st.n_fd > 0) == (explode and fd_step > 0)


def test_sandwich_intervals_are_honest_for_correlated_residuals():
    """Smooth residuals (model error) make s^2 (J^T J)^-1 too narrow; the HAC sandwich is not, nor too wide.

    A straight line through AR(1) noise of lag-1 correlation 0.9, 400 samples x 8 channels per
    trial, 2 trials: the spread of the estimate over 300 noise draws against both interval widths.
    """
    rng = np.random.default_rng(3)
    m, n_t, rho = 400, 2, 0.9
    t = np.linspace(0, 1, m)
    X = np.stack([np.ones(m), t], 1)                       # (m, 2), alike for every channel
    # rows in the residual layout of a trial: m samples x 3 displacements, then m x 5 torques
    Jl = np.concatenate([np.concatenate([np.repeat(X, 3, 0), np.repeat(X, 5, 0)]) for _ in range(n_t)])
    est, sd_gn, sd_hac = [], [], []
    for _ in range(300):
        e = np.zeros((n_t, m, 8))
        w = rng.normal(size=(n_t, m, 8))
        for k in range(1, m):
            e[:, k] = rho * e[:, k - 1] + np.sqrt(1 - rho**2) * w[:, k]
        r = np.concatenate([np.concatenate([e[i, :, :3].ravel(), e[i, :, 3:].ravel()]) for i in range(n_t)])
        beta = -np.linalg.lstsq(Jl, r, rcond=None)[0]
        res = r + Jl @ beta
        est.append(beta)
        sd_gn.append(np.sqrt(np.diag(uncertainty.covariance(Jl, res, 2)[0])))
        sd_hac.append(np.sqrt(np.diag(uncertainty.covariance_hac(Jl, res, n_t, m)[0])))
    true_sd = np.std(est, axis=0)
    ratio_gn = np.median(sd_gn, axis=0) / true_sd
    ratio_hac = np.median(sd_hac, axis=0) / true_sd
    print("GN/true", ratio_gn, "HAC/true", ratio_hac)
    assert np.all(ratio_gn < 0.5)                          # the plain intervals are several times too narrow
    assert np.all((ratio_hac > 0.7) & (ratio_hac < 1.4))   # the sandwich is right within the kernel's bias


def test_consider_covariance_carries_the_error_of_parameters_held_fixed():
    """A fixed parameter measured with error biases the estimate; the consider covariance predicts the spread.

    Linear model y = A theta + B s + noise, s drawn around its measured value on every draw but held at
    the measurement by the fit (as the set-up d0 and strap positions are): the spread of the estimate
    over draws against s^2 (J^T J)^-1 alone and with ``uncertainty.consider_covariance``.
    """
    rng = np.random.default_rng(11)
    t = np.linspace(0, 1, 200)
    A = np.stack([np.sin(3 * t), t], 1)
    B = np.stack([np.sin(3 * t) + 0.3 * t, np.cos(2 * t)], 1)      # confounded with A's first column
    sigma, sd_s = 0.05, np.array([0.02, 0.01])
    theta, s0 = np.array([1.0, -0.5]), np.array([0.1, 0.2])
    est = []
    for _ in range(3000):
        s_true = s0 + sd_s * rng.standard_normal(2)
        y = A @ theta + B @ s_true + sigma * rng.standard_normal(t.size)
        est.append(np.linalg.lstsq(A, y - B @ s0, rcond=None)[0])
    spread = np.std(est, axis=0)
    J, C = A / sigma, (B / sigma) * sd_s                          # weighted residual (A th + B s - y) / sigma
    gn = np.linalg.inv(J.T @ J)                                   # noise alone (s^2 = 1 by construction)
    extra, G = uncertainty.consider_covariance(J, C)
    np.testing.assert_allclose(G, -np.linalg.lstsq(A, B, rcond=None)[0] * sd_s, rtol=1e-9)
    pred_gn, pred = np.sqrt(np.diag(gn)), np.sqrt(np.diag(gn + extra))
    print("spread", spread, "noise alone", pred_gn, "with consider", pred)
    assert pred_gn[0] < 0.5 * spread[0] and pred_gn[1] < 0.8 * spread[1]   # the fixed parameters matter
    np.testing.assert_allclose(pred, spread, rtol=0.06)           # ... and the consider covariance has them


@functools.cache
def _fitted_bounds():
    """Every name a recipe can fit (device and participant parameters, the channel delays) and its bounds."""
    names = ([n for n in params.flat_names() if n.startswith(DEVICE_PREFIXES + PARTICIPANT_PREFIXES)]
             + list(residuals.OFFSET_NAMES))
    return names, *residuals.bounds(names)


@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_bound_transforms_map_inside_the_bounds_and_back(data):
    """The fit's transforms over every fitted name's bounds: any unconstrained value maps inside them, and
    back to itself.

    ``to_physical`` (scaled sigmoid) of any ``u`` lies in [lo, hi] -- a parameter set that
    ``params.check`` accepts -- and ``to_unconstrained(to_physical(u)) == u`` up to the conditioning
    of the logit, ``eps e^|u|`` (|u| <= 20, where the sigmoid is not saturated; measured: at most
    1.5e-7 at 20).
    """
    names, lo, hi = _fitted_bounds()
    u = data.draw(arrays(np.float64, len(names), elements=st.floats(-1e4, 1e4)), label="u")
    x = np.asarray(residuals.to_physical(u, lo, hi))
    assert np.all((lo <= x) & (x <= hi)), [(n, a, v, b) for n, a, v, b in zip(names, lo, x, hi) if not a <= v <= b]
    model = [j for j, n in enumerate(names) if n not in residuals.OFFSET_NAMES]
    params.check(params.with_values(params.default_params(), [names[j] for j in model], x[model]))
    w = data.draw(arrays(np.float64, len(names), elements=st.floats(-20.0, 20.0)), label="moderate u")
    back = residuals.to_unconstrained(np.asarray(residuals.to_physical(w, lo, hi)), lo, hi)
    np.testing.assert_array_less(np.abs(back - w), 1e-13 + 1e-14 * np.exp(np.abs(w)))


def test_bound_transforms_keep_the_default_values():
    """Physical -> unconstrained -> physical is the identity at the default values (and zero delays)."""
    names, lo, hi = _fitted_bounds()
    flat = params.to_flat(params.default_params())
    x0 = np.array([flat.get(n, 0.0) for n in names])
    again = np.asarray(residuals.to_physical(residuals.to_unconstrained(x0, lo, hi), lo, hi))
    np.testing.assert_array_less(np.abs(again - x0), 1e-9 * np.abs(x0) + 1e-9 * (hi - lo))
