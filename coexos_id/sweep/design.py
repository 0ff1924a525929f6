"""The sampling design of a sweep: the sample points of its parameters, deterministic from the seed.

Designs: ``grid`` is the full factorial of every parameter's points (a range
needs ``steps``); ``lhs`` and ``sobol`` draw ``n_samples`` points of the range
parameters with :mod:`scipy.stats.qmc`, and every listed parameter's values are
crossed with that set (each listed value gets the whole design), so the table
has ``n_samples * prod(len(values))`` rows.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from coexos_id.sweep.config import ParamAxis, SweepConfig


def design(cfg: SweepConfig) -> np.ndarray:
    """The sample points, (n_total, n_parameters) in SI, columns in ``cfg.names`` order (deterministic)."""
    from scipy.stats import qmc
    axes = cfg.parameters
    lists = [a for a in axes if a.is_list]
    ranges = [a for a in axes if not a.is_list]

    def scale(a: ParamAxis, u: np.ndarray) -> np.ndarray:
        if a.log:
            return a.lo * (a.hi / a.lo) ** u
        return a.lo + (a.hi - a.lo) * u

    if cfg.design == "grid":
        pts = [np.array(a.values) if a.is_list else scale(a, np.linspace(0.0, 1.0, a.steps)) for a in axes]
        grid = np.meshgrid(*pts, indexing="ij")
        out = np.stack([g.ravel() for g in grid], axis=1)
    else:
        d = len(ranges)
        if cfg.design == "lhs":
            u = qmc.LatinHypercube(d, rng=cfg.seed).random(cfg.n_samples)
        else:
            u = qmc.Sobol(d, scramble=True, rng=cfg.seed).random_base2(int(math.log2(cfg.n_samples)))
        cont = np.stack([scale(a, u[:, i]) for i, a in enumerate(ranges)], axis=1)
        combos = list(itertools.product(*[a.values for a in lists])) or [()]
        out = np.empty((len(combos) * cfg.n_samples, len(axes)))
        ri = [i for i, a in enumerate(axes) if not a.is_list]
        li = [i for i, a in enumerate(axes) if a.is_list]
        for c, combo in enumerate(combos):
            rows = slice(c * cfg.n_samples, (c + 1) * cfg.n_samples)
            out[rows, ri] = cont
            for j, v in zip(li, combo):
                out[rows, j] = v
    # Ranges are closed: guard against rounding of the log scale.
    for i, a in enumerate(axes):
        if not a.is_list:
            out[:, i] = np.clip(out[:, i], a.lo, a.hi)
    return out


def n_total(cfg: SweepConfig) -> int:
    """Rows of the sweep's table: the design's points times every combination of listed values."""
    lists = math.prod(len(a.values) for a in cfg.parameters if a.is_list)
    if cfg.design == "grid":
        return lists * math.prod(a.steps for a in cfg.parameters if not a.is_list)
    return lists * cfg.n_samples
