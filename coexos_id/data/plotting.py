"""Figures of one trial (matplotlib, Agg backend: no display needed).

``plot_trial`` draws the paper's views of a trial: d1-d3 against the
elevation angle (R2), ascent and descent in different colours so the
hysteresis loops show (paper Figs. 14-16), and the five joint torques against
time (Fig. 17 shows T2).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from coexos_id import fileio
from coexos_id.data import trialio
from coexos_id.model import names


def _figure():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def direction_of_motion(phi_rad: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    """+1 while elevating, -1 while lowering, 0 at rest (below 5 % of the peak speed)."""
    rate = np.gradient(phi_rad, time_s)
    peak = np.max(np.abs(rate)) if rate.size else 0.0
    out = np.sign(rate)
    out[np.abs(rate) < 0.05 * peak] = 0.0
    return out


def plot_trial(columns: dict[str, np.ndarray], meta: dict, out: str | os.PathLike, *, title: str = "",
               overwrite: bool = False) -> Path:
    """Write a PNG of one trial's displacements vs elevation and torques vs time; returns its path."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    plt = _figure()
    t = np.asarray(columns[trialio.TIME])
    phi = np.degrees(np.asarray(columns[f"angle_{names.R2}_rad"]))
    direction = direction_of_motion(np.radians(phi), t)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    disp = [c for c in trialio.DISPLACEMENTS + ("d4_m",) if c in columns]
    for ax, c in zip((axes[0, 0], axes[0, 1], axes[1, 0]), disp[:3]):
        d = np.asarray(columns[c]) * 1e3
        ax.plot(phi, d, color="0.8", lw=0.8, zorder=1)
        for sgn, colour, label in ((1, "tab:red", "elevation"), (-1, "tab:blue", "descent")):
            m = direction == sgn
            ax.plot(np.where(m, phi, np.nan), np.where(m, d, np.nan), color=colour, lw=1.6, label=label, zorder=2)
        ax.set_xlabel("elevation angle phi (R2) [deg]")
        ax.set_ylabel(f"{c.removesuffix('_m')} [mm]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    ax = axes[1, 1]
    for c in trialio.TORQUES:
        ax.plot(t, columns[c], lw=1.0, label=c.removeprefix("torque_").removesuffix("_nm"))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torque-sensor torque [N*m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8, ncol=5)
    head = title or meta.get("trial", "")
    exp = meta.get("experiment", "?")
    what = "designed session trial" if exp == "designed" else f"Experiment {exp}"
    cond = (f"{what}, plane {meta.get('plane_deg', '?')} deg, "
            f"elbow {meta.get('elbow_deg', '?')} deg, locked {meta.get('locked', '?')}, "
            f"strapped {meta.get('strapped', '?')}")
    fig.suptitle(f"{head}\n{cond}" if head else cond, fontsize=10)
    try:
        fileio.write_atomic(out, lambda tmp: fig.savefig(tmp, dpi=110, metadata={"Software": None}), suffix=".png")
    finally:
        plt.close(fig)
    return out
