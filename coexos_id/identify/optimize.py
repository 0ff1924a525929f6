"""The optimisers: THE Levenberg-Marquardt loop, its guard against exploding Jacobians, and the optax loop.

:func:`levenberg_marquardt` is the one damped Gauss-Newton loop of the package, on any objective
``evaluate(u, jacobian) -> (r, J | None, aux)``.  Its users:

* the fit (``run.py``) and the consider refits (``uncertainty.py``), through
  :func:`fit_levenberg_marquardt`: the recipe's settings on a ``FitProblem``, with the guard;
* multiple shooting (``shooting.solve``) on the lifted unknowns, the step limit on the parameters only;
* the benchmark against mujoco.sysid (``benchmarks/fit_vs_mujoco_sysid/run.py``) on its bare-MJCF
  objective.

Pure NumPy around the caller's compiled functions; logging goes to the ``coexos_id.identify``
logger, progress and checkpoints to the caller's ``on_step``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__package__)        # "coexos_id.identify"

OPTAX_PATIENCE = 50         # iterations without a gain of `tolerance` after which an optax fit stops
LAMBDA_UP, LAMBDA_DOWN, LAMBDA_MIN = 4.0, 3.0, 1e-9
LAMBDA_MAX = 1e12           # a damping above it moves nothing that a float64 step can hold


def lm_step(J: np.ndarray, r: np.ndarray, lam: float) -> np.ndarray:
    """Levenberg-Marquardt step with Marquardt's diagonal scaling: (J^T J + lam diag(J^T J)) du = -J^T r."""
    return lm_solve(J.T @ J, J.T @ r, lam)


def lm_solve(JtJ: np.ndarray, g: np.ndarray, lam: float, mu: float = 0.0, mask: np.ndarray | None = None) -> np.ndarray:
    """:func:`lm_step` from the normal equations ``J^T J``, ``g = J^T r``; ``mu`` adds Levenberg's identity
    damping ``mu I`` (on the entries of ``mask``) to Marquardt's ``lam diag(J^T J)`` (the trust region's)."""
    d = np.maximum(np.diag(JtJ), 1e-12 * max(np.max(np.diag(JtJ)), 1e-300))
    A = JtJ + lam * np.diag(d)
    if mu > 0:
        A = A + mu * np.diag(np.ones(len(g)) if mask is None else mask)
    try:
        return -np.linalg.solve(A, g)
    except np.linalg.LinAlgError:
        return -np.linalg.lstsq(A, g, rcond=None)[0]


def predicted_fall(J: np.ndarray, r: np.ndarray) -> float:
    """The fall of ``0.5 |r|^2`` that the undamped Gauss-Newton step predicts, ``0.5 g^T (J^T J)^+ g``
    with ``g = J^T r``: zero exactly where the gradient is (the linear model's optimum)."""
    du = -np.linalg.lstsq(J, r, rcond=None)[0]
    return 0.5 * float(r @ r) - 0.5 * float(np.sum((r + J @ du) ** 2))


@dataclasses.dataclass(frozen=True)
class LMOptions:
    """Settings of :func:`levenberg_marquardt`.

    Each iteration tries ``lm_step(J, r, lam)``, raising lambda x4 until the cost falls (``tries``
    evaluated steps at most, and only while the linear model of the step predicts a fall of at least
    ``tolerance`` of the cost; a step within 1 % of the one just refused is not evaluated again and
    is not a try), and
    lowers it /3 (not below 1e-9) after an accepted step.  ``max_step`` > 0 is a trust region in
    unconstrained units: a step whose largest entry among the first ``clipped`` (None: all) exceeds it
    is damped until it does not (``trusted_step``), and scaled down if it still does.  Stops when the
    undamped Gauss-Newton step predicts a fall below ``tolerance`` of the cost (:func:`predicted_fall`),
    no step lowers the cost, the relative fall of an accepted step is below ``tolerance``, its largest
    entry is below ``step_tolerance``, or after ``iterations``.  ``pattern_moves`` = k > 0: after every
    k accepted steps, a pattern move along their sum (:func:`pattern_move`; residuals only).
    """
    iterations: int
    lambda0: float = 1e-2
    tolerance: float = 1e-6
    max_step: float = 0.0
    clipped: int | None = None
    tries: int = 10
    step_tolerance: float = 1e-8
    pattern_moves: int = 0

    def clip(self, du: np.ndarray) -> np.ndarray:
        big = self.largest(du)
        return du * (self.max_step / big) if big > self.max_step else du

    def largest(self, du: np.ndarray) -> float:
        return float(np.max(np.abs(du[:self.clipped]))) if self.max_step > 0 else 0.0

    def trusted_step(self, JtJ: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
        """The Levenberg-Marquardt step, damped into the trust region where it leaves it.

        Where the step's largest entry exceeds ``max_step``, identity damping ``mu I`` is added (``mu``
        x4 from 1e-9 of the largest curvature, then bisected; linear algebra only, no rollout) until it does not: in
        unconstrained units, where the trust region is a box, that shortens the weak directions first
        and keeps the well-determined ones.  Scaling the whole step down instead lets the weakest
        direction lead it: on the bundled cohort's 165 unknowns the forearm's rotational damping took
        the whole 0.5 while the median unknown moved 0.008, and the cost fell 1-2 % an iteration as
        lambda went to 1e-9 (fit/README.md, "Measured set-up").  ``clip`` stays as the backstop.
        """
        du = lm_solve(JtJ, g, lam)
        if self.max_step <= 0 or self.largest(du) <= self.max_step:
            return du
        mask = np.zeros(len(g))
        mask[:self.clipped] = 1.0
        inside = lambda m: self.largest(lm_solve(JtJ, g, lam, m, mask)) <= self.max_step
        hi = 1e-9 * max(float(np.max(np.diag(JtJ))), 1e-300)
        for _ in range(60):
            if inside(hi):
                break
            hi *= LAMBDA_UP
        lo = hi / LAMBDA_UP
        for _ in range(8):            # the smallest such mu to ~2 % (bisection in log mu)
            mid = np.sqrt(lo * hi)
            lo, hi = (lo, mid) if inside(mid) else (mid, hi)
        return self.clip(lm_solve(JtJ, g, lam, hi, mask))


@dataclasses.dataclass(frozen=True)
class JacobianGuard:
    """Central differences where exact Jacobians mislead (fit/README.md, "Uncertainty").

    ``fd_jacobian(u)``: the objective's Jacobian by central differences at a macroscopic step
    (``fd_step``, for the log): the slope of a cost that is rough at small scales.  A Jacobian is
    *sane* while it is finite and no column has grown past ``blowup`` times its norm in the start
    Jacobian (the scale of an exploding stick-slip tangent).
    """
    fd_jacobian: Callable[[np.ndarray], np.ndarray]
    blowup: float
    fd_step: float

    def check(self, J0: np.ndarray) -> Callable[[np.ndarray], bool]:
        """``sane(J)`` against the column norms of the start Jacobian ``J0``."""
        ref_norms = np.maximum(np.linalg.norm(J0, axis=0), 1e-300)

        def sane(J) -> bool:
            norms = np.linalg.norm(J, axis=0)
            return bool(np.all(np.isfinite(J)) and np.all(norms < self.blowup * ref_norms))
        return sane


@dataclasses.dataclass
class OptimizerState:
    """Where an optimiser is (in ``on_step``) or stopped: the point, its residual ``r`` (and Jacobian
    ``J`` and the caller's ``aux``, unless the caller did not want the last ones), the damping, the
    costs ``0.5 |r|^2`` from the start, iterations run, central-difference Jacobians taken by the
    guard, and why it stopped (``"iterations"``, ``"predicted"``, ``"no improvement"``, ``"tolerance"``,
    ``"step"``, ``"diverged"``, ``"patience"``)."""
    u: np.ndarray
    r: np.ndarray
    J: np.ndarray
    aux: object
    lam: float
    history: list
    iterations: int = 0
    converged: bool = False
    n_fd: int = 0
    stop: str = "iterations"
    n_pattern: int = 0


def cost_of(r: np.ndarray) -> float:
    """``0.5 |r|^2``; infinite where the residual is not finite (a diverged simulation)."""
    return 0.5 * float(r @ r) if np.all(np.isfinite(r)) else math.inf


def levenberg_marquardt(evaluate, u: np.ndarray, r: np.ndarray, J: np.ndarray, aux, options: LMOptions, *,
                        guard: JacobianGuard | None = None, lam: float | None = None, history: list | None = None,
                        final_jacobian: bool = True, on_step=None, label: str = "") -> OptimizerState:
    """Levenberg-Marquardt from ``u`` (residual ``r``, Jacobian ``J``) on ``evaluate(u, jacobian: bool) -> (r, J, aux)``.

    ``options``: :class:`LMOptions`.  With a ``guard`` the Jacobians are checked: where one is not
    sane (a column exploded), or the last step's gain ratio was below 1/4 (a rough cost), the step
    uses the guard's central differences; where no step of the exact Jacobian helps, it retries once
    with them (lambda back at ``lambda0``).  ``lam``, ``history``: where a resumed loop left off.
    ``final_jacobian = False``: the Jacobian at the end point is not computed (``J`` is the last one
    used, ``r`` the end point's).  ``on_step(state)`` after every accepted step; ``label`` prefixes the
    log lines.  ``converged`` is a Python bool: no step lowers the cost, or the tolerances stopped it.
    """
    say = f"{label}: " if label else ""
    cost = 0.5 * float(r @ r)
    st = OptimizerState(u, r, J, aux, options.lambda0 if lam is None else lam,
                        [cost] if not history else list(history))
    sane = guard.check(J) if guard is not None else None
    use_fd = False
    anchor, since = st.u, 0           # where the accepted steps of the next pattern move began
    for it in range(options.iterations):
        st.iterations = it + 1
        number = len(st.history)      # the iteration's number counted from the start of a resumed fit
        if guard is not None and (use_fd or not sane(st.J)):
            # Forward-mode tangents grow without bound where the stick-slip of a slider turns chaotic
            # (fit/README.md, "Uncertainty"): the exact derivative of that point is useless for a step,
            # and so is a linear model that predicted the last step badly.
            log.info("%siteration %d: %s; using central differences (step %.3g)", say, number,
                     "the linear model predicted the last step badly" if use_fd and sane(st.J)
                     else "the exact Jacobian explodes (stick-slip)", guard.fd_step)
            st.J = guard.fd_jacobian(st.u)
            st.n_fd += 1
        if predicted_fall(st.J, st.r) < options.tolerance * cost:
            # The Gauss-Newton step itself would gain less than the tolerance: the gradient is zero to
            # the tolerance, and the damped tries could only confirm it (each costs a rollout).
            log.info("%sthe Gauss-Newton step would lower the cost by less than %.2g of it: converged",
                     say, options.tolerance)
            st.converged, st.stop = True, "predicted"
            break
        step = _damped_step(evaluate, st, cost, options, guard, f"{say}iteration {number}")
        if step is None:
            log.info("%sno step lowers the cost any more (lambda %.3g): converged", say, st.lam)
            st.converged, st.stop = True, "no improvement"
            break
        du, r_new, cost_new = step
        if guard is not None:
            predicted = cost - 0.5 * float(np.sum((st.r + st.J @ du) ** 2))
            use_fd = (cost - cost_new) < 0.25 * predicted          # gain ratio below 1/4: a rough cost
        before = cost
        st.u, st.r, cost = st.u + du, r_new, cost_new
        st.lam = max(st.lam / LAMBDA_DOWN, LAMBDA_MIN)
        since += 1
        if options.pattern_moves and since >= options.pattern_moves:
            u_p, r_p, cost_p, t = pattern_move(evaluate, st.u, st.r, cost, st.u - anchor)
            if t > 0:
                log.info("%siteration %d: a pattern move along the last %d steps (x%g) lowered the cost by %.4g",
                         say, number, since, t, cost - cost_p)
                st.u, st.r, cost = u_p, r_p, cost_p
                st.n_pattern += 1
            anchor, since = st.u, 0
        rel = (before - cost) / max(before, 1e-300)
        st.history.append(cost)
        small = np.max(np.abs(du)) < options.step_tolerance
        st.converged = bool(rel < options.tolerance or small)
        if st.converged:
            st.stop = "tolerance" if rel < options.tolerance else "step"
        if final_jacobian or not (st.converged or it + 1 == options.iterations):
            st.r, st.J, st.aux = evaluate(st.u, True)
        if on_step is not None:
            on_step(st)
        if st.converged:
            break
    return st


def pattern_move(evaluate, u: np.ndarray, r: np.ndarray, cost: float, d: np.ndarray, doublings: int = 6):
    """Hooke and Jeeves' pattern move: ``u + t d`` for t = 1, 2, 4, ... while the cost falls ->
    ``(u, r, cost, t)`` of the best point (``t = 0``: none lowered it; residuals only, no Jacobian).

    ``d`` is the sum of the last accepted steps.  Where a cost is rough across a narrow curved valley the
    damped steps stay short although the cost along their sum is smooth: on the bundled cohort
    (``benchmarks/cohort_fit``) seven iterations lowered it by 11.6, and four times their sum from the
    same start by 22.2 (fit/README.md, "The cohort fit").
    """
    best = (u, r, cost, 0.0)
    t = 1.0
    for _ in range(doublings):
        r_t = evaluate(u + t * d, False)[0]
        cost_t = cost_of(r_t)
        if not cost_t < best[2]:
            break
        best = (u + t * d, r_t, cost_t, t)
        t *= 2.0
    return best


def _damped_step(evaluate, st: OptimizerState, cost: float, options: LMOptions, guard, where: str):
    """The inner loop: raise lambda until a step lowers the cost -> ``(du, r_new, cost_new)`` or None.

    With a ``guard``, a second round from central differences where the first found no step
    (``st.J``, ``st.n_fd``, ``st.lam`` are updated in place).
    """
    st.lam = max(st.lam, LAMBDA_MIN)     # a caller's lambda of 0 would never grow (a checkpoint's is checked on resume)
    for attempt in range(2):
        refused, tried = None, 0
        JtJ, g = st.J.T @ st.J, st.J.T @ st.r
        while tried < options.tries and st.lam < LAMBDA_MAX:
            du = options.trusted_step(JtJ, g, st.lam)
            if cost - 0.5 * float(np.sum((st.r + st.J @ du) ** 2)) < options.tolerance * cost:
                break       # even the linear model gains less than the tolerance: larger lambdas gain less
            if refused is not None and np.max(np.abs(du - refused)) < 1e-2 * np.max(np.abs(refused)):
                # The same step as the one just refused (lambda still far below the curvature, or
                # ``max_step`` binding): not a try.  After a run of accepted steps lambda sits near its
                # floor, and counting these spent the tries before the steps differed: a fit stopped,
                # "converged", without a step of the curvature's scale evaluated (tests/test_optimize.py).
                st.lam *= LAMBDA_UP
                continue
            tried += 1
            r_new = evaluate(st.u + du, False)[0]
            cost_new = cost_of(r_new)
            if cost_new < cost:
                return du, r_new, cost_new
            refused = du
            st.lam *= LAMBDA_UP     # a fixed factor: on a rough cost the step that helps lies between
        if guard is None or attempt == 1:
            return None
        log.info("%s: no step of the exact Jacobian helps; retrying with central differences", where)
        st.J = guard.fd_jacobian(st.u)
        st.n_fd += 1
        st.lam = options.lambda0
    return None


def fit_options(cfg, iterations: int) -> LMOptions:
    """The recipe's (``FitConfig``) settings of the loop, for ``iterations``."""
    return LMOptions(iterations, cfg.lambda0, cfg.tolerance, cfg.max_step, pattern_moves=cfg.pattern_moves)


def jacobian_guard(pb, cfg) -> JacobianGuard | None:
    """The fit's guard on ``pb`` (a ``FitProblem``): central differences of step ``cfg.fd_step``; None
    where ``fd_step`` is 0 or every Jacobian is one already (``jacobian = "fd"``)."""
    if not (cfg.fd_step > 0 and pb.jacobian_mode != "fd"):
        return None
    return JacobianGuard(lambda u: pb.evaluate(u, "fd")[1], cfg.jacobian_blowup, cfg.fd_step)


def problem_objective(pb):
    """``evaluate(u, jacobian) -> (r, J | None, r_by_trial)`` of a ``FitProblem`` in its recipe's Jacobian mode."""
    return lambda u, jacobian: pb.evaluate(u, "recipe" if jacobian else None)


def fit_levenberg_marquardt(pb, cfg, u: np.ndarray, r: np.ndarray, J: np.ndarray, r_t, *, iterations: int,
                            **kw) -> OptimizerState:
    """:func:`levenberg_marquardt` with the recipe ``cfg``'s settings and guard on ``pb``'s objective.

    ``aux`` of the result is the residual by trial (``r_t``).  Keywords as there.
    """
    return levenberg_marquardt(problem_objective(pb), u, r, J, r_t, fit_options(cfg, iterations),
                               guard=jacobian_guard(pb, cfg), **kw)


def optax_minimize(evaluate, u: np.ndarray, r: np.ndarray, J: np.ndarray, aux, *, optimizer: str,
                   learning_rate: float, iterations: int, tolerance: float, history: list,
                   patience: int = OPTAX_PATIENCE, on_step=None) -> OptimizerState:
    """optax's ``optimizer`` on the cost ``0.5 |r|^2`` with gradient ``J^T r``; keeps the best point.

    ``evaluate(u, True) -> (r, J, aux)`` as for :func:`levenberg_marquardt`.  Stops after
    ``iterations``, or when the best cost has not fallen by a relative ``tolerance`` in ``patience``
    iterations (converged): a first-order method with a constant rate overshoots along stiff
    directions, so its cost rises for a while between gains; or where the simulation diverges.  A
    resumed fit restarts the optimiser's moments from zero (the checkpoint holds the point, not the
    optimiser state).  ``on_step(state)`` after every step: ``state.u`` is the best point so far,
    ``state.history[-1]`` the cost of the last step.  Returns the state at the best point.
    """
    import optax
    opt = getattr(optax, optimizer)(learning_rate)
    opt_state = opt.init(np.asarray(u))
    best_cost = 0.5 * float(r @ r)
    best = (u, r, J, aux)
    st = OptimizerState(u, r, J, aux, learning_rate, history)
    last_gain = 0
    for it in range(iterations):
        st.iterations = it + 1
        updates, opt_state = opt.update(J.T @ r, opt_state, u)
        u = np.asarray(optax.apply_updates(u, updates), float)
        r, J, aux = evaluate(u, True)
        cost = 0.5 * float(r @ r) if np.all(np.isfinite(r)) and np.all(np.isfinite(J)) else math.inf
        if not math.isfinite(cost):
            log.warning("optax step %d: the simulation diverged at the %s step; keeping the best point "
                        "(lower learning_rate)", it + 1, optimizer)
            st.stop = "diverged"
            break
        st.history.append(cost)
        if cost < best_cost * (1 - tolerance):
            last_gain = it
        if cost < best_cost:
            best_cost, best = cost, (u, r, J, aux)
        st.u = best[0]
        if on_step is not None:
            on_step(st)
        if it - last_gain >= patience:
            st.converged, st.stop = True, "patience"
            break
    st.u, st.r, st.J, st.aux = best
    return st
