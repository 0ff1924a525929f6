"""Choosing a session from candidate trials: greedy by information per second, then exchanges.

The criterion is the expected value, over draws from the prior, of a function of the predicted
covariance (``information.criterion``: D, A or E).  Information is additive over trials, so every
candidate's information is computed once per draw and a session's criterion is a sum and a small
eigenvalue problem: a search over sets of building blocks costs nothing beside the simulations.

Why a search and not gradients: the sessions are discrete (conditions, which joints move) and the
cost of a trajectory through the sliders' stick-slip has no useful derivative with respect to its
timing (fit/README.md, "Jacobians").  The search is Fedorov's exchange algorithm (1972) with a
budget: greedy forward selection by the criterion's improvement per second of trial, then swaps of a
chosen trial for an unchosen one while any swap that fits the budget improves the criterion, then
greedy additions into what the swaps freed.  Each candidate is used at most once.
"""

from __future__ import annotations

import numpy as np

from coexos_id.design.information import criterion


def expected_criterion(infos_by_draw, prior_precision: np.ndarray, chosen, objective: str) -> float:
    """Mean over draws of the criterion of the prior plus the chosen trials' information."""
    P = np.diag(prior_precision)
    return float(np.mean([criterion(P + sum((infos[i] for i in chosen), np.zeros_like(P)), objective)
                          for infos in infos_by_draw]))


def choose(infos_by_draw, durations_s, budget_s: float, prior_precision: np.ndarray, objective: str = "D",
           max_passes: int = 20) -> list[int]:
    """Indices of the candidates that make the session (at most ``budget_s`` of trial time)."""
    dur = np.asarray(durations_s, float)
    score = lambda sel: expected_criterion(infos_by_draw, prior_precision, sel, objective)
    chosen: list[int] = []
    chosen, current = _fill(chosen, score(chosen), dur, budget_s, score)
    for _ in range(max_passes):
        swap = _best_swap(chosen, current, dur, budget_s, score)
        if swap is None:
            break
        chosen, current = swap
        chosen, current = _fill(chosen, current, dur, budget_s, score)
    return chosen


def _fill(chosen: list[int], current: float, dur: np.ndarray, budget_s: float, score):
    """Add, one at a time, the candidate with the largest improvement per second that still fits."""
    while True:
        used = float(dur[chosen].sum()) if chosen else 0.0
        best, best_rate = None, 0.0
        for j in range(dur.size):
            if j in chosen or used + dur[j] > budget_s + 1e-9:
                continue
            gain = current - score(chosen + [j])
            if gain / dur[j] > best_rate:
                best, best_rate = j, gain / dur[j]
        if best is None:
            return chosen, current
        chosen = chosen + [best]
        current = score(chosen)


def _best_swap(chosen: list[int], current: float, dur: np.ndarray, budget_s: float, score):
    """The swap (chosen -> unchosen) that fits the budget and improves the criterion most, or None."""
    used = float(dur[chosen].sum())
    best = None
    for k, i in enumerate(chosen):
        for j in range(dur.size):
            if j in chosen or used - dur[i] + dur[j] > budget_s + 1e-9:
                continue
            sel = chosen[:k] + [j] + chosen[k + 1:]
            s = score(sel)
            if s < current - 1e-9 * max(1.0, abs(current)) and (best is None or s < best[1]):
                best = (sel, s)
    return best
