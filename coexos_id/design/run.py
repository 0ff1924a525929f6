"""``design_session``: from a prior and a budget to a session, and what it is predicted to give.

Steps: draws from the prior (its mean first); the candidates the controller's task check accepts
(``control.task_check``, the check ``coexos-id control`` runs before it moves anything); each
candidate's information at every draw, and that of the paper's protocol cut to the same budget;
the search (``search.choose``); the predicted covariance of the designed session and of the
paper's protocol at the prior's mean.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from coexos_id.design import candidates as blocks
from coexos_id.design import information, search
from coexos_id.experiments import session_plan
from coexos_id.identify.config import PARTICIPANT_PREFIXES, FitConfig, select_names
from coexos_id.model import params
from coexos_id.physics.sim import Simulator


class DesignError(ValueError):
    """A design that cannot be made; the message says why and what to change."""


@dataclasses.dataclass
class DesignResult:
    session: session_plan.Session
    paper: session_plan.Session
    names: tuple[str, ...]
    prior_values: np.ndarray
    designed: information.Prediction          # at the prior's mean
    protocol: information.Prediction          # the paper's protocol cut to the budget, at the prior's mean
    criterion_designed: float                 # expected over the draws
    criterion_protocol: float
    objective: str
    draws: int
    candidates: int
    refused: dict                             # candidate id -> why it was left out (task check, smoothness)
    wall_time_s: float


def prior_draws(prior: params.Params, prior_std: dict[str, float], names: tuple[str, ...], count: int,
                seed: int) -> list[params.Params]:
    """The prior's mean, then ``count - 1`` draws: each named parameter log-normal with the prior's
    relative spread (so it stays positive), clipped into its bounds."""
    rng = np.random.default_rng(seed)
    flat = params.to_flat(prior)
    specs = params.spec_table()
    out = [prior]
    for _ in range(count - 1):
        vals = {}
        for n in names:
            rel = prior_std.get(n, 0.0) / abs(flat[n]) if flat[n] else 0.0
            vals[n] = float(np.clip(flat[n] * math.exp(rel * rng.standard_normal()), specs[n].lo, specs[n].hi))
        out.append(params.from_flat(vals, prior))
    return out


def design_session(prior: params.Params, prior_std: dict[str, float], cfg: FitConfig, *, budget_s: float = 60.0,
                   objective: str = "D", draws: int = 3, seed: int = 0, profile=None, library=None,
                   side: str = "right", sex: str = "male", progress=None) -> DesignResult:
    """Design a session of at most ``budget_s`` of trial time for the recipe's participant parameters."""
    from coexos_id.control import task_check
    from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
    t0 = time.perf_counter()
    progress = progress or (lambda line: None)
    if objective not in information.CRITERIA:
        raise DesignError(f"objective {objective!r}: choose one of {information.CRITERIA}")
    names = select_names(cfg.participant, PARTICIPANT_PREFIXES, "participant")
    if not names:
        raise DesignError("the fit recipe fits no participant parameter: nothing to design for")
    missing = [n for n in names if not prior_std.get(n)]
    if len(missing) == len(names):
        raise DesignError("the prior has no spread for any fitted parameter (a cohort fit's params.json has "
                          "'cohort'); without it the design cannot be robust to the prior or weigh the parameters")
    profile = profile if profile is not None else load_profile(DEFAULT_PROFILE)
    library = list(library) if library is not None else blocks.library()
    if not library:
        raise DesignError("no candidate trial: the elbow and pronation blocks need the forearm strapped "
                          "(conditions III and IV)")
    refused = {t.id: task_check.task_problems(profile, t, prior, side=side, sex=sex) for t in library}
    refused = {k: v for k, v in refused.items() if v}
    cands = [t for t in library if t.id not in refused]
    if not cands:
        raise DesignError("the device profile's task check refuses every candidate trial: "
                          + "; ".join(f"{k}: {v[0]}" for k, v in list(refused.items())[:3]))
    paper = session_plan.paper_protocol(budget_s)
    sim = Simulator(side, sex, cfg.substeps, timestep=cfg.timestep_s)
    P = information.relative_prior_precision(names, prior, prior_std)
    truths = prior_draws(prior, prior_std, names, draws, seed)
    progress(f"smoothness: the information of {len(cands)} candidates at two difference steps")
    first = information.trial_information(cands, prior, cfg, sim)
    rough = _rough(cands, first, information.trial_information(
        cands, prior, dataclasses.replace(cfg, fd_step=cfg.fd_step / information.SMOOTHNESS_STEP_DIVISOR), sim))
    refused.update(rough)
    keep = [i for i, t in enumerate(cands) if t.id not in rough]
    cands = [cands[i] for i in keep]
    if not cands:
        raise DesignError("every candidate's information depends on the difference step (stick-slip switching): "
                          "nothing to design with")
    infos, paper_infos = [[first[i] for i in keep]], [information.trial_information(paper.trials, prior, cfg, sim)]
    for k, truth in enumerate(truths[1:], start=2):
        progress(f"draw {k}/{draws}: the information of {len(cands)} candidates and of the paper's protocol")
        infos.append(information.trial_information(cands, truth, cfg, sim))
        paper_infos.append(information.trial_information(paper.trials, truth, cfg, sim))
    chosen = search.choose(infos, [t.duration_s for t in cands], budget_s, P, objective)
    if not chosen:
        raise DesignError(f"no candidate fits a budget of {budget_s:g} s (the shortest is "
                          f"{min(t.duration_s for t in cands):.1f} s)")
    session, order = _ordered_session(cands, chosen, budget_s, objective)
    flat = params.to_flat(prior)
    return DesignResult(
        session, paper, names, np.array([flat[n] for n in names]),
        information.predict([infos[0][i] for i in order], P, names),
        information.predict(paper_infos[0], P, names),
        search.expected_criterion(infos, P, order, objective),
        search.expected_criterion(paper_infos, P, list(range(len(paper.trials))), objective),
        objective, draws, len(cands), refused, time.perf_counter() - t0)


def _rough(cands, info_h, info_small) -> dict[str, list[str]]:
    """Candidates whose information changes with the difference step (``information.step_sensitivity``)."""
    out = {}
    for t, a, b in zip(cands, info_h, info_small):
        f = information.step_sensitivity(a, b)
        if f > information.SMOOTHNESS_FACTOR:
            out[t.id] = [f"its information changes {f:.1f}x when the difference step is divided by "
                         f"{information.SMOOTHNESS_STEP_DIVISOR:g} (stick-slip switching: not what Gauss-Newton "
                         "can use)"]
    return out


def _ordered_session(cands, chosen: list[int], budget_s: float,
                     objective: str) -> tuple[session_plan.Session, list[int]]:
    """The chosen trials grouped by condition (fewest lock and strap changes), in the paper's order,
    and their candidate indices in that order."""
    conds = list(blocks.CONDITIONS)
    order = sorted(chosen, key=lambda i: (conds.index(cands[i].id.split("-")[0]), cands[i].id))
    trials = tuple(dataclasses.replace(cands[i], id=f"S{k + 1:02d}-{cands[i].id}") for k, i in enumerate(order))
    changes = sum(1 for a, b in zip(trials, trials[1:]) if (a.locked, a.strapped) != (b.locked, b.strapped))
    return session_plan.Session(
        trials, name=f"designed session ({objective}-optimal, {budget_s:g} s budget)",
        description=f"{len(trials)} trials, {sum(t.duration_s for t in trials):.1f} s of movement, "
                    f"{changes} change(s) of locks or straps between trials"), order
