"""A prior for a design without a cohort fit: the synthetic population's spread around the defaults.

``coexos-id design --prior population`` and the benchmark use it; a clinic designs from its cohort
fit's ``params.json`` (``identify.results.load_prior``), whose spreads are measured.
"""

from __future__ import annotations

import math

from coexos_id.data import population
from coexos_id.model import params


def relative_spread(name: str) -> float:
    """The population's relative standard deviation of a participant parameter (0 if it has none).

    Log-normal spreads: ``sqrt(exp(sd^2) - 1)``; the tissue's hysteresis elements add the per-cuff
    common factor (``population.TISSUE_SCALE_SD``); normal spreads are absolute and not used here."""
    pr = population.spread_for(name, population.PARTICIPANT_SPREADS)
    if pr is None or pr.kind != "lognormal":
        return 0.0
    sd = pr.sd
    if ".hysteresis_" in name:
        sd = math.hypot(sd, population.TISSUE_SCALE_SD)
    return math.sqrt(math.expm1(sd ** 2))


def population_prior(names, base: params.Params | None = None) -> tuple[params.Params, dict[str, float]]:
    """``(the defaults, {name: std})`` for the participant parameters ``names``."""
    base = base or params.default_params()
    flat = params.to_flat(base)
    return base, {n: relative_spread(n) * abs(flat[n]) for n in names if relative_spread(n) > 0}
