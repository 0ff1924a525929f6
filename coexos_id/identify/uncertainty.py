"""Uncertainty of a fit: Gauss-Newton and sandwich covariances, identifiability, intervals, consider analysis.

:func:`covariance` (``s^2 (J^T J)^-1``, white residuals) and :func:`covariance_hac` (Newey-West
sandwich over time, for residuals that are smooth in time); fit/README.md, "Uncertainty", says
why the second is the default.  :func:`consider_shifts` refits with each parameter held fixed
moved by one standard deviation (the measurement error of the set-up) and
:func:`consider_analysis` turns the moves into the covariance they add; :func:`consider_covariance`
is the first-order version of the same.
"""

from __future__ import annotations

import logging

import numpy as np

from coexos_id.identify import optimize
from coexos_id.identify.config import DEVICE_PREFIXES, FitConfig
from coexos_id.identify.residuals import dphys_du, to_physical

log = logging.getLogger(__package__)        # "coexos_id.identify"


def covariance(J: np.ndarray, r: np.ndarray, n_params: int) -> tuple[np.ndarray, float]:
    """Covariance of ``u`` from the Gauss-Newton Hessian, scaled by the residual variance."""
    dof = max(r.size - n_params, 1)
    s2 = float(r @ r) / dof
    JtJ = J.T @ J
    try:
        cov = np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(JtJ)
    return cov * s2, s2


def consider_covariance(J: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the uncertainty of parameters held fixed adds to the covariance of ``u`` (consider covariance).

    ``J`` (R, n): the weighted residuals' Jacobian with respect to the unknowns; ``C`` (R, m): with
    respect to the parameters held fixed ("considered"), each column scaled by that parameter's
    standard deviation.  To first order a fixed value off by one standard deviation moves the
    least-squares estimate by ``G = -(J^T J)^-1 J^T C``; independent errors add ``G G^T``.
    Returns ``(G G^T, G)``.
    """
    H = J.T @ J
    try:
        G = -np.linalg.solve(H, J.T @ C)
    except np.linalg.LinAlgError:
        G = -np.linalg.pinv(H) @ (J.T @ C)
    return G @ G.T, G


def time_scores(J: np.ndarray, r: np.ndarray, n_trials: int, m: int) -> np.ndarray:
    """Per-sample contributions ``J_t^T r_t`` to the gradient, (n_trials, m, n).

    Rows are laid out as ``residuals.make_trial_residual`` writes them, trial after
    trial: ``m`` samples x 3 displacements, then ``m`` x 5 torques; rows after
    the trials' (prior rows) are ignored here.  The channels of one sample are
    summed, so correlations between channels at equal times are kept.
    """
    R = 8 * m
    g = J[: n_trials * R].reshape(n_trials, R, -1) * r[: n_trials * R].reshape(n_trials, R, 1)
    return (g[:, : 3 * m].reshape(n_trials, m, 3, -1).sum(2)
            + g[:, 3 * m:].reshape(n_trials, m, 5, -1).sum(2))


def hac_bandwidth(scores: np.ndarray, max_lag: int | None = None) -> int:
    """Bartlett-kernel bandwidth from an AR(1) fit of each score series (Andrews 1991, eq. 6.4).

    ``scores``: (n_trials, m, n).  Residuals of a simulation model that misses
    something are smooth in time (lag-1 autocorrelation 0.9-0.99 seen in the
    recovery tests), so the fixed rule-of-thumb lag ``4 (m/100)^(2/9)`` would
    undercount them badly; the plug-in rule grows with the autocorrelation.
    """
    n_t, m, n = scores.shape
    max_lag = max_lag or max(1, m // 2)
    num = den = 0.0
    for j in range(n):
        x, y = scores[:, 1:, j].ravel(), scores[:, :-1, j].ravel()
        yy = float(y @ y)
        if yy <= 0:
            continue
        rho = float(np.clip((x @ y) / yy, -0.99, 0.99))
        s2 = float(np.mean((x - rho * y) ** 2))
        num += 4 * rho**2 * s2**2 / ((1 - rho) ** 6 * (1 + rho) ** 2)
        den += s2**2 / (1 - rho) ** 4
    if den <= 0:
        return 0
    alpha = num / den
    return int(min(max_lag, np.floor(1.1447 * (alpha * m) ** (1.0 / 3.0))))


def covariance_hac(J: np.ndarray, r: np.ndarray, n_trials: int, m: int, bandwidth: int | None = None,
                   ) -> tuple[np.ndarray, dict]:
    """Sandwich covariance of ``u`` robust to residuals correlated in time (Newey-West, Bartlett kernel).

    ``cov = H^-1 Omega H^-1`` with ``H = J^T J`` and ``Omega`` the long-run
    variance of the per-sample scores (:func:`time_scores`), summed over trials
    (trials are independent recordings).  Prior rows (after the trials') count
    with their nominal variance ``J_p^T J_p``.  With white residuals of the
    assumed noise level this equals :func:`covariance`; with smooth residuals
    (model error, unmodelled delays, resampling) it is wider by the factor the
    autocorrelation calls for.  It is never narrower than :func:`covariance`: a
    sandwich below the model-based variance is the estimator's own sampling error
    (large where a parameter's scores sit in a few samples), not information --
    each standard deviation is floored at
    Gauss-Newton's, the correlations are the sandwich's.  Returns ``(cov, info)``;
    ``info`` has the bandwidth and the sandwich's standard-deviation inflation
    against :func:`covariance` per parameter, before the floor.
    """
    n = J.shape[1]
    S = time_scores(J, r, n_trials, m)
    L = hac_bandwidth(S) if bandwidth is None else int(bandwidth)
    omega = np.einsum("tki,tkj->ij", S, S)
    for lag in range(1, min(L, m - 1) + 1):
        w = 1.0 - lag / (L + 1.0)
        G = np.einsum("tki,tkj->ij", S[:, lag:], S[:, :-lag])
        omega += w * (G + G.T)
    Jp = J[n_trials * 8 * m:]
    omega += Jp.T @ Jp
    H = J.T @ J
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        Hi = np.linalg.pinv(H)
    cov = Hi @ omega @ Hi
    cov = 0.5 * (cov + cov.T)
    gn, _ = covariance(J, r, n)
    infl = np.sqrt(np.diag(cov) / np.maximum(np.diag(gn), 1e-300))
    floor = np.maximum(infl, 1.0) / np.maximum(infl, 1e-150)
    cov = cov * np.outer(floor, floor)
    return cov, {"bandwidth": L, "sd_inflation": infl}


def confidence_intervals(u: np.ndarray, cov: np.ndarray, lo: np.ndarray, hi: np.ndarray, z: float = 1.959964):
    """95 % intervals in physical units: the unconstrained interval mapped through the monotone transform."""
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    lo_x = np.asarray(to_physical(u - z * sd, lo, hi))
    hi_x = np.asarray(to_physical(u + z * sd, lo, hi))
    return lo_x, hi_x


def identifiability(J: np.ndarray, labels: list[str], x: np.ndarray, rel_tol: float = 1e-3, top: int = 3):
    """Fisher-information SVD in relative units: weak directions and the parameters that make them.

    Columns are scaled by the parameter values (``d r / d log x``) so that the
    singular values compare relative changes.  Returns a list of dicts
    ``{"singular_value", "relative", "combination": [(label, weight), ...]}`` for
    every direction whose singular value is below ``rel_tol`` of the largest.
    """
    scale = np.where(np.abs(x) > 0, np.abs(x), 1.0)
    Js = J * scale[None, :]
    _, s, vt = np.linalg.svd(Js, full_matrices=False)
    out = []
    for k in np.flatnonzero(s < rel_tol * s[0]):
        v = vt[k]
        order = np.argsort(-np.abs(v))[:top]
        out.append({"singular_value": float(s[k]), "relative": float(s[k] / s[0]),
                    "combination": [(labels[i], float(v[i])) for i in order]})
    return s, out


# ---------------------------------------------------------------------------
# Consider analysis: the error of parameters held fixed

def consider_shifts(pb, u: np.ndarray, cfg: FitConfig, converged: bool = True, r0=None, J0=None,
                    ) -> tuple[np.ndarray, list[str], list[float]]:
    """How far the estimate moves when a parameter held fixed is one standard deviation off (consider analysis).

    For each entry of ``cfg.consider`` and each sign: the fixed value moved by one standard
    deviation (``FitProblem.with_fixed_shift``), a Levenberg-Marquardt refit of ``pb`` from ``u`` (at
    most ``cfg.consider_iterations``), the move of the unknowns.  Refits of both signs, not the
    first-order shift ``-(J^T J)^-1 J^T C`` (:func:`consider_covariance`): on the recovery problem a
    0.5 mm error of d0 moved l0 by 30-38 standard errors one way and 9 the other, against 12 from
    first order (fit/README.md, "Considered parameters").  The fixed values are data of the batch, so
    nothing recompiles.  A device parameter is one entry shared by every trial; a participant's
    (set-up, anthropometrics) one per participant, their measurement errors being independent;
    entries that change no residual are skipped.  Returns ``(shifts (n_unknowns, 2 m), labels, sds)``,
    the columns of the +1 sd refits first, then of the -1 sd ones; the covariance they add is
    ``shifts @ shifts.T / 2``.  ``converged = False`` (``u`` is not the optimum): the moves are taken
    against a refit of the unshifted problem, so that what the refits still converge does not count
    as a shift.  ``r0``, ``J0``: the objective and its Jacobian at ``u`` where the caller has them.
    """
    owners = [t.participant for t in pb.trials]
    if r0 is None or J0 is None:
        r0, J0, _ = pb.evaluate(u, "recipe")
    cost0 = 0.5 * float(r0 @ r0)
    log.info("consider analysis: %s moved by +-1 sd, a refit of at most %d iterations each%s",
             ", ".join(n for n, _ in cfg.consider), cfg.consider_iterations,
             "" if converged else " (and one of the unshifted problem: the fit had not converged)")
    refits = [] if converged else [(pb, r0)]
    labels, sds = [], []
    for name, sd in cfg.consider:
        groups = ([(name, [True] * len(owners))] if name.startswith(DEVICE_PREFIXES) else
                  [(f"{pid}/{name}", [o == pid for o in owners]) for pid in pb.layout.participants])
        for label, mask in groups:
            shifted = [pb.with_fixed_shift(name, sign * sd, mask) for sign in (1.0, -1.0)]
            r = shifted[0].evaluate(u)[0]
            if 0.5 * float(r @ r) == cost0:
                continue                                  # the parameter does not reach these trials
            refits += [(shifted[0], r), (shifted[1], shifted[1].evaluate(u)[0])]
            labels.append(label)
            sds.append(sd)
    ends = _run_refits(refits, u, J0, cfg, parallel=pb.engine == "native")
    ref = u if converged else ends.pop(0)
    if not labels:
        return np.zeros((u.size, 0)), [], []
    moved = [end - ref for end in ends]
    return np.stack(moved[0::2] + moved[1::2], axis=1), labels, sds


def _run_refits(refits, u: np.ndarray, J: np.ndarray, cfg: FitConfig, parallel: bool) -> list[np.ndarray]:
    """:func:`_refit` of each ``(problem, residual at u)``, in order; on threads where ``parallel`` (the
    native engine's rollouts release the GIL, and one refit's single rollouts use one core)."""
    if not parallel or len(refits) < 2:
        return [_refit(p, u, r, J, cfg) for p, r in refits]
    from concurrent.futures import ThreadPoolExecutor

    from coexos_id.physics.backend import default_threads
    with ThreadPoolExecutor(max_workers=default_threads(len(refits))) as ex:
        return list(ex.map(lambda job: _refit(job[0], u, job[1], J, cfg), refits))


def _refit(pb, u: np.ndarray, r: np.ndarray, J: np.ndarray, cfg: FitConfig) -> np.ndarray:
    """A refit from ``u`` (residual ``r``, Jacobian ``J`` of a nearby problem): the fit's own loop
    (``optimize.fit_levenberg_marquardt``), at most ``cfg.consider_iterations`` iterations."""
    return optimize.fit_levenberg_marquardt(pb, cfg, u, r, J, None, iterations=cfg.consider_iterations,
                                            final_jacobian=False, label="consider refit").u


def consider_analysis(pb, u: np.ndarray, cfg: FitConfig, converged: bool, r: np.ndarray, J: np.ndarray,
                      cov: np.ndarray) -> tuple[np.ndarray, dict]:
    """The covariance the considered parameters add to ``cov`` (of ``u``) by :func:`consider_shifts`, and
    the record of it: the parameters and their sds, each unknown's sd inflation, the shifts in physical
    units per +-1 sd.  ``r``, ``J``: the objective and its Jacobian at ``u``."""
    shifts, c_labels, c_sds = consider_shifts(pb, u, cfg, converged, r, J)
    extra = 0.5 * shifts @ shifts.T
    dxdu = np.asarray(dphys_du(u, pb.lo, pb.hi))
    labels = pb.layout.labels()
    m = len(c_labels)
    info = {
        "parameters": dict(zip(c_labels, c_sds)),
        "sd_inflation": [float(v) for v in np.sqrt(1.0 + np.diag(extra) / np.maximum(np.diag(cov), 1e-300))],
        "shift_per_sd": {lab: {"+1 sd": dict(zip(labels, (dxdu * shifts[:, j]).tolist())),
                               "-1 sd": dict(zip(labels, (dxdu * shifts[:, m + j]).tolist()))}
                         for j, lab in enumerate(c_labels)}}
    return extra, info
