"""Profile-likelihood intervals: the values of one unknown that its block's data and prior do not reject.

A linearised interval (``uncertainty.confidence_intervals``) takes the cost as quadratic in ``u``.
Along a flat, curved valley it is not: on seed 2020's cohort P03's forearm length traded with the
hand's and the forearm's masses at a fixed gravity moment about the elbow, and the fitted length's
linear interval (+-5 mm) lay 21 mm from the truth (benchmarks/cohort_fit/README.md, session 20).

The profile of unknown ``k`` is ``p(v) = min cost(u)`` over the rest of its block with ``u_k = v`` held,
and its 95 % interval is ``{v : p(v) - p(u_k) <= D}`` (Venzon and Moolgavkar 1988; Raue et al.
2009).  The threshold ``D`` is calibrated so that for a linear model the profile interval *is* the
fit's reported linear interval::

    D = z^2 sd_k^2 / (2 (H_b^-1)_kk),     H_b = J_b^T J_b, the block's Gauss-Newton matrix,

``sd_k`` the reported standard deviation (sandwich, considered parameters, and for a participant's
entry what the device's uncertainty adds, :func:`threshold`).  For the whole problem with
Gauss-Newton intervals this is the textbook ``chi2_1(0.95) s^2 / 2``.  A participant's block (its
entries and its trials' channel offsets, :func:`participant_block`) is refitted with the device and
the other participants held: exact for them (no other trial sees its entries), a sixth of a
3-participant cohort's Jacobian, and what it adds to the linear interval is the participant's own
nonlinearity.  A device parameter's block is the whole problem.

A profile is local: its refits follow the basin the fit is in.  At seed 2020's optimum P03's block has
two minima 50 apart at one forearm length, and the profile from the fit's point stays in its own
(benchmarks/cohort_fit/README.md, session 21).

Pure NumPy around ``FitProblem.evaluate_block`` and the package's one Levenberg-Marquardt loop.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import logging
import math

import numpy as np

from coexos_id.identify import optimize
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.residuals import to_physical

log = logging.getLogger(__package__)        # "coexos_id.identify"

Z95 = 1.959964
TOLERANCE = 0.025       # an end is found where sqrt(rise / D) is within this of 1: the rise within 5 % of D
WIDEST = 8.0            # an end further than this many linear half-widths out is reported open
LOWER = 0.05            # a profile point this fraction of D below the optimum: the fit had not converged there
POINTS = 8              # refits per side at most


@dataclasses.dataclass(frozen=True)
class Block:
    """The entries of ``u`` refitted at each point of a profile (``free``, sorted) and the trials that see them."""
    free: np.ndarray
    trials: tuple[int, ...]


def participant_block(layout, pid: str) -> Block:
    """A participant's entries and its trials' channel offsets, and its trials."""
    trials = tuple(i for i, p in enumerate(layout.trial_participants) if p == pid)
    k = layout.participants.index(pid)
    p0 = layout.n_device + k * layout.n_participant
    t0 = layout.n_device + layout.n_participant * len(layout.participants)
    n_o = len(layout.trial_param_names)
    free = list(range(p0, p0 + layout.n_participant))
    free += [t0 + i * n_o + o for i in trials for o in range(n_o)]
    return Block(np.array(sorted(free), int), trials)


def whole_block(layout) -> Block:
    """Every entry and every trial (a device parameter's block)."""
    return Block(np.arange(layout.size), tuple(range(len(layout.trials))))


def block_of(layout, index: int) -> Block:
    """The block an entry of ``u`` is profiled in: its participant's, or the whole problem for a device entry."""
    if index < layout.n_device:
        return whole_block(layout)
    k = (index - layout.n_device) // layout.n_participant
    return participant_block(layout, layout.participants[k])


def block_rows(pb, block: Block) -> np.ndarray:
    """The rows of ``pb.evaluate``'s objective that belong to ``block``, in ``evaluate_block``'s order."""
    R = 8 * int(pb.batch.t_meas.shape[1])
    rows = [np.arange(i * R, (i + 1) * R) for i in block.trials]
    if pb.prior is not None:
        has = np.isfinite(pb.prior.mean)
        prior_row = np.cumsum(has) - 1 + len(pb.trials) * R
        rows.append(prior_row[block.free][has[block.free]])
    return np.concatenate(rows).astype(int)


def refit_block(pb, u: np.ndarray, block: Block, options: optimize.LMOptions, label: str = "block refit",
                on_step=None) -> tuple[np.ndarray, optimize.OptimizerState]:
    """``u`` with ``block``'s entries refitted by Levenberg-Marquardt (the rest held) -> ``(u, state)``; the
    state's costs are the block's.  Where a profile found a point below the fit's (``lower_cost_found``),
    the fit had not converged in that block, and this is the cheap way on (a sixth of a 3-participant
    cohort's Jacobian per iteration).  ``on_step(u)`` after every accepted step, with the whole ``u``."""
    evaluate = lambda v, jac: (*pb.evaluate_block(_put(u, block.free, v), block.trials, block.free, jac), None)
    r, J, _ = evaluate(u[block.free], True)
    step = None if on_step is None else (lambda st: on_step(_put(u, block.free, st.u)))
    st = optimize.levenberg_marquardt(evaluate, u[block.free], r, J, None, options, final_jacobian=False,
                                      label=label, on_step=step)
    return _put(u, block.free, st.u), st


def profile_point(pb, u: np.ndarray, index: int, value: float, options: optimize.LMOptions, H: np.ndarray | None = None,
                  ) -> tuple[float, np.ndarray | None, str]:
    """One point of the profile of entry ``index`` of ``u`` (the fit's point): held at the physical ``value``,
    the rest of its block refitted from the linear model's shift -> ``(rise of the block's cost, u at the
    end or None where the simulation diverged, how the refit ended)``.  ``H``: the block's Gauss-Newton
    matrix at ``u`` (one block Jacobian when not given).  What :func:`profile_side` does at each point, for
    a point of one's choosing."""
    from coexos_id.identify.residuals import to_unconstrained
    block = block_of(pb.layout, index)
    k = int(np.searchsorted(block.free, index))
    r, J = pb.evaluate_block(u, block.trials, block.free, H is None)
    H = J.T @ J if H is None else H
    rest = np.array([j for j in range(block.free.size) if j != k], int)
    delta = float(to_unconstrained(np.array([value]), pb.lo[index:index + 1], pb.hi[index:index + 1])[0]) - u[index]
    v_hat = u[block.free]
    slope = -np.linalg.solve(H[np.ix_(rest, rest)], H[rest, k])
    evaluate = lambda v, jac: pb.evaluate_block(_put(u, block.free, v), block.trials, block.free, jac)
    rise, w, how = _point(evaluate, k, v_hat[k] + delta, v_hat[rest] + slope * delta, 0.5 * float(r @ r), options,
                          f"profile point {value:.6g}")
    return rise, (None if w is None else _put(u, block.free, np.insert(w, k, v_hat[k] + delta))), how


def selected(patterns: tuple[str, ...], layout) -> list[int]:
    """Entries of ``u`` that the recipe's ``profile`` patterns name: globs over the labels (``P03/arm.*``)
    or over the flat names (``arm.forearm_length_m``: every participant's); the channel offsets are not
    profiled.  A pattern that names no fitted entry is an error."""
    labels = layout.labels()
    n_fitted = layout.n_device + layout.n_participant * len(layout.participants)
    out = []
    for pat in patterns:
        hits = [j for j in range(n_fitted)
                if fnmatch.fnmatchcase(labels[j], pat) or fnmatch.fnmatchcase(labels[j].split("/")[-1], pat)]
        if not hits:
            offsets = any(fnmatch.fnmatchcase(lab, pat) or fnmatch.fnmatchcase(lab.split("/")[-1], pat)
                          for lab in labels[n_fitted:])
            raise FitError(f"profile: {pat!r} " + ("names only channel offsets, which are not profiled (their "
                                                   "intervals are linear)" if offsets else
                                                   "names no fitted parameter") +
                           "; profile takes the recipe's device, participant and [fit.measured] names "
                           "(`coexos-id params --list`), e.g. \"arm.forearm_length_m\" or \"P01/arm.*\"")
        out += [j for j in hits if j not in out]
    return out


def threshold(sd_k: float, H_block: np.ndarray, k_local: int, z: float = Z95) -> float:
    """``D = z^2 sd_k^2 / (2 (H_b^-1)_kk)``: the rise of the block's cost at which the profile of a linear
    model reaches the reported interval ``u_k +- z sd_k`` (module docstring)."""
    e = np.zeros(H_block.shape[0])
    e[k_local] = 1.0
    try:
        hkk = float(np.linalg.solve(H_block, e)[k_local])
    except np.linalg.LinAlgError:
        hkk = float(np.linalg.pinv(H_block)[k_local, k_local])
    return 0.5 * z * z * sd_k * sd_k / max(hkk, 1e-300)


@dataclasses.dataclass
class Side:
    """One side of a profile: the points evaluated ``(delta, rise)`` (rise None where the simulation
    diverged) and where the threshold is crossed."""
    sign: float
    points: list = dataclasses.field(default_factory=list)
    end: float = math.nan           # offset of the end from u_k (unconstrained), signed
    open: bool = False              # the threshold was not reached: the interval goes on beyond ``end``
    converged: bool = True          # False: the points ran out first; ``end`` is the bracket's outer end
    refits: int = 0


def profile_side(evaluate, v_hat: np.ndarray, k: int, sign: float, width: float, D: float, c0: float,
                 H: np.ndarray, options: optimize.LMOptions, steps: int = POINTS, label: str = "profile") -> Side:
    """One side of the profile of entry ``k`` of a block objective ``evaluate(v, jacobian) -> (r, J)``
    (``v`` the block's entries, optimum ``v_hat`` of cost ``c0``, Gauss-Newton matrix ``H``).

    Each point holds ``v_k = v_hat_k + delta`` and refits the rest (:func:`optimize.levenberg_marquardt`
    with ``options``) from the nearest point so far, moved by the linear model's conditional shift
    ``-H_oo^-1 H_ok delta``.  The end is the root of ``q - 1``, ``q = sqrt(rise / D)`` (``|delta| /
    width`` for a linear model): from ``|delta| = width`` outwards along the secant of ``q`` through the
    last two points (1.25-4x further each time; 4x where ``q`` stops rising: a profile that levels off
    below the threshold) until the root is bracketed, then regula falsi with the Illinois rule (a curved
    profile would hold one end of the bracket), kept a tenth of the bracket off its ends, and a
    bisection after any step that did not halve the bracket (a steep wall) or where the simulation
    diverged (an infinite rise).  Found
    where ``|q - 1| < TOLERANCE``; open beyond ``WIDEST`` half-widths; where the ``steps`` points run
    out first, the bracket's outer end, not converged (the conservative end).
    """
    n = v_hat.size
    rest = np.array([j for j in range(n) if j != k], int)
    try:
        slope = -np.linalg.solve(H[np.ix_(rest, rest)], H[rest, k])
    except np.linalg.LinAlgError:
        slope = -np.linalg.pinv(H[np.ix_(rest, rest)]) @ H[rest, k]
    side = Side(sign)
    known = [(0.0, v_hat[rest])]                # (|delta|, rest of v at that point)
    lo, hi, kept = [0.0, -1.0], None, None       # bracket ends (|delta|, q - 1); which end the last point kept
    a, span = width, math.inf                    # the next |delta|; the bracket's width before the last point
    for _ in range(steps):
        near = min(known, key=lambda p: abs(p[0] - a))
        # The linear model's shift matters: on seed 2020's P03, with the forearm's length held 5.6 mm out, the
        # cost from it fell 2.5 below the fit's in 3 iterations, from the unshifted rest it stayed 7.2 above
        # after 9 (the cost along the length alone rose 2,700; benchmarks/cohort_fit/README.md, session 21).
        rise, w_end, how = _point(evaluate, k, v_hat[k] + sign * a, near[1] + slope * sign * (a - near[0]), c0,
                                  options, label)
        side.refits += 1
        finite = math.isfinite(rise)
        side.points.append((sign * a, rise if finite else None))
        if finite:
            known.append((a, w_end))
        f = math.sqrt(max(rise, 0.0) / D) - 1.0 if finite else math.inf
        log.info("%s: %+.4g (unconstrained) from the optimum: the cost rises %.4g (threshold %.4g), %s",
                 label, sign * a, rise, D, how)
        if abs(f) < TOLERANCE:
            side.end = sign * a
            return side
        if hi is None and f < 0:
            if a >= WIDEST * width:
                side.end, side.open = sign * a, True
                return side
            slope = (f - lo[1]) / (a - lo[0])            # of q along |delta|, from the last point (or the optimum)
            guess = a - f / slope if slope > 0 else 4.0 * a
            lo = [a, f]
            a = min(max(guess, 1.25 * a), 4.0 * a, WIDEST * width)
            continue
        if hi is None:
            hi = [a, f]
        elif f > 0:
            hi = [a, f]
            if kept == "hi":
                lo[1] *= 0.5
            kept = "hi"
        else:
            lo = [a, f]
            if kept == "lo":
                hi[1] *= 0.5
            kept = "lo"
        halved = hi[0] - lo[0] <= 0.5 * span
        span = hi[0] - lo[0]
        if math.isfinite(hi[1]) and halved:         # regula falsi, kept a tenth of the bracket off its ends
            a = min(max(_secant(lo, hi), lo[0] + 0.1 * span), hi[0] - 0.1 * span)
        else:
            a = 0.5 * (lo[0] + hi[0])
    side.converged = False
    if hi is None:
        side.end, side.open = sign * lo[0], True
    else:
        side.end = sign * hi[0]
    return side


def _point(evaluate, k: int, fixed: float, w0: np.ndarray, c0: float, options: optimize.LMOptions, label: str):
    """One profile point: entry ``k`` held at ``fixed``, the rest refitted from ``w0`` -> ``(rise of the cost
    over c0, the rest at the end or None, how the refit ended)``; an infinite rise where it diverged."""
    def reduced(w, jacobian):
        r, J = evaluate(np.insert(w, k, fixed), jacobian)
        return r, (None if J is None else np.delete(J, k, axis=1)), None

    r0, J0, _ = reduced(w0, True)
    if not (np.all(np.isfinite(r0)) and np.all(np.isfinite(J0))):
        return math.inf, None, "the simulation diverged at the start of the refit"
    st = optimize.levenberg_marquardt(reduced, w0, r0, J0, None, options, final_jacobian=False, label=label)
    return optimize.cost_of(st.r) - c0, st.u, f"after {st.iterations} iterations ({st.stop})"


def _secant(lo, hi) -> float:
    """Where the line through the bracket's ends ``(|delta|, q - 1)`` crosses zero."""
    return lo[0] - lo[1] * (hi[0] - lo[0]) / max(hi[1] - lo[1], 1e-12)


def profile_intervals(pb, cfg: FitConfig, u: np.ndarray, r: np.ndarray, J: np.ndarray, cov: np.ndarray,
                      z: float = Z95) -> tuple[dict[int, tuple[float, float]], dict]:
    """The profile-likelihood 95 % interval of every entry the recipe's ``profile`` names.

    ``u``, ``r``, ``J``, ``cov``: the fit's optimum, its objective and Jacobian there, and the covariance
    of its reported intervals.  Returns ``({index: (lo, hi) physical}, record)``: the record per label
    has the estimate, the linear and the profile interval (an open side at the parameter's bound), the
    threshold, which ends are open and which were found before the points ran out (``converged``), the
    points ``[value, rise of the cost]`` (None where the simulation diverged) and the number of refits, or
    ``skipped`` and why (a linear sd of 0: the linear interval is kept); ``lower_cost_found`` where a point
    cost less than the optimum (the fit had not converged in that block: its interval is measured from
    the fit's point, and a warning says so).  Both sides of every entry are refitted on threads where
    the engine is native (its rollouts release the GIL) and no device entry (a whole-problem block) is named.
    """
    lay = pb.layout
    labels = lay.labels()
    indices = selected(cfg.profile, lay)
    options = dataclasses.replace(optimize.fit_options(cfg, cfg.profile_iterations), pattern_moves=0)
    jobs, record = [], {}
    for g in indices:
        block = block_of(lay, g)
        rows = block_rows(pb, block)
        Jb, rb = J[rows][:, block.free], r[rows]
        H = Jb.T @ Jb
        k = int(np.searchsorted(block.free, g))
        sd = math.sqrt(max(float(cov[g, g]), 0.0))
        D = threshold(sd, H, k, z) if sd > 0 else 0.0
        if not (math.isfinite(sd) and sd > 0 and math.isfinite(D) and D > 0):
            record[labels[g]] = {"skipped": "its linear standard deviation is 0 or not finite (a direction the data and "
                                            "the prior do not reach): the linear interval is kept"}
            log.warning("profile of %s: %s", labels[g], record[labels[g]]["skipped"])
            continue
        evaluate = lambda v, jac, block=block: pb.evaluate_block(_put(u, block.free, v), block.trials, block.free, jac)
        for sign in (1.0, -1.0):
            jobs.append((g, sign, evaluate, u[block.free], k, z * sd, D, 0.5 * float(rb @ rb), H,
                         f"profile of {labels[g]} ({'+' if sign > 0 else '-'})"))
    log.info("profile likelihood: %d entries (%s), both sides, at most %d points each of %d iterations",
             len(indices), ", ".join(labels[g] for g in indices), POINTS, cfg.profile_iterations)

    def run(job):
        g, sign, evaluate, v_hat, k, width, D, c0, H, label = job
        return profile_side(evaluate, v_hat, k, sign, width, D, c0, H, options, label=label)

    # Threads for participants' blocks only: each rollout batch has its own memory budget
    # (backend.LANE_BATCH_BYTES), and the whole problem's Jacobians on two threads would take twice it.
    whole = any(g < lay.n_device for g in indices)
    sides = _map(run, jobs, parallel=pb.engine == "native" and not whole)
    x_of = lambda g, d: float(to_physical(np.array([u[g] + d]), pb.lo[g:g + 1], pb.hi[g:g + 1])[0])
    ends = {}
    for (g, sign, _, _, _, width, D, _, _, _), side in zip(jobs, sides):
        rec = record.setdefault(labels[g], {"estimate": x_of(g, 0.0), "threshold": D, "refits": 0, "points": [],
                                            "open": [False, False], "converged": [True, True],
                                            "linear": [x_of(g, -width), x_of(g, width)]})
        i = 0 if sign < 0 else 1
        rec["refits"] += side.refits
        rec["points"] += [[x_of(g, d), rise] for d, rise in side.points]
        rec["open"][i], rec["converged"][i] = side.open, side.converged
        # an open side: nothing up to the last point was rejected, and beyond it nothing was tried -- the bound
        ends.setdefault(g, [0.0, 0.0])[i] = (float((pb.lo if sign < 0 else pb.hi)[g]) if side.open
                                             else x_of(g, side.end))
    out = {}
    for g, (lo, hi) in ends.items():
        rec = record[labels[g]]
        rec["points"].sort(key=lambda p: p[0])
        rec["profile"] = [lo, hi]
        lowest = min((rise for _, rise in rec["points"] if rise is not None), default=0.0)
        if lowest < -LOWER * rec["threshold"]:
            rec["lower_cost_found"] = -lowest
            log.warning("profile of %s: a point costs %.4g less than the fit's optimum; the fit had not converged "
                        "in this block (its interval is measured from the fit's point); refit with more "
                        "iterations or from that point (profile.refit_block)", labels[g], -lowest)
        if not all(rec["converged"]):
            log.warning("profile of %s: the %d points of a side ran out before its end was found; the bracket's "
                        "outer end is reported (raise profile_iterations, or look at its points)", labels[g], POINTS)
        out[g] = (lo, hi)
        log.info("profile of %s: %.6g, 95 %% [%.6g, %.6g]%s (linear [%.6g, %.6g]), %d refits", labels[g],
                 rec["estimate"], lo, hi, " (open: the bound)" if any(rec["open"]) else "", *rec["linear"],
                 rec["refits"])
    return out, record


def _put(u: np.ndarray, free: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``u`` with ``u[free] = v`` (a copy)."""
    w = np.array(u, float)
    w[free] = v
    return w


def _map(fn, jobs, parallel: bool):
    """``[fn(job) for job in jobs]``, on threads where ``parallel``."""
    if not parallel or len(jobs) < 2:
        return [fn(j) for j in jobs]
    from concurrent.futures import ThreadPoolExecutor

    from coexos_id.physics.backend import default_threads
    with ThreadPoolExecutor(max_workers=default_threads(len(jobs))) as ex:
        return list(ex.map(fn, jobs))
