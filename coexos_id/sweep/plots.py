"""Sensitivity views of a sweep table: rank correlations, metric-vs-parameter scatter, pairwise heat maps.

The maths (:func:`spearman_matrix`, :func:`binned_mean`) is pure NumPy/SciPy;
the plotting functions only draw what those return.  Files are written
atomically and never replace an existing file unless asked.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from coexos_id import fileio

DEFAULT_METRICS = ("d3_max_m", "d3_loop_area_m_rad", "torque_R2_rms_nm", "force_upper_arm_peak_n",
                   "range_violation_time_s")


def table_columns(table) -> dict[str, np.ndarray]:
    return {n: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names}


def default_metrics(cols: dict[str, np.ndarray], labels) -> list[str]:
    """The headline metrics of every experiment that vary across the sweep."""
    out = []
    for lab in labels:
        for m in DEFAULT_METRICS:
            c = f"{lab}.{m}"
            if c in cols and np.nanstd(cols[c].astype(float)) > 0:
                out.append(c)
    return out


def spearman_matrix(cols: dict[str, np.ndarray], params, metrics) -> np.ndarray:
    """Spearman rank correlation of each metric (rows) with each parameter (columns); NaN rows dropped.

    A global, model-free sensitivity measure: +1 when the metric grows
    monotonically with the parameter over the sweep, 0 when unrelated.
    """
    from scipy.stats import spearmanr
    out = np.full((len(metrics), len(params)), np.nan)
    for i, m in enumerate(metrics):
        y = cols[m].astype(float)
        for j, p in enumerate(params):
            x = cols[p].astype(float)
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.sum() >= 3 and np.ptp(x[ok]) > 0 and np.ptp(y[ok]) > 0:
                out[i, j] = spearmanr(x[ok], y[ok]).statistic
    return out


def binned_mean(x, y, z, bins: int):
    """Mean of ``z`` in a ``bins x bins`` grid over the ranges of ``x`` and ``y`` (NaN where empty).

    Returns ``(mean (bins_y, bins_x), x_edges, y_edges)``.
    """
    x, y, z = (np.asarray(a, float) for a in (x, y, z))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    x, y, z = x[ok], y[ok], z[ok]
    xe = np.linspace(x.min(), x.max(), bins + 1)
    ye = np.linspace(y.min(), y.max(), bins + 1)
    total, _, _ = np.histogram2d(y, x, bins=(ye, xe), weights=z)
    count, _, _ = np.histogram2d(y, x, bins=(ye, xe))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan), xe, ye


def _save(fig, path: Path, overwrite: bool) -> Path:
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    fileio.write_atomic(path, lambda t: fig.savefig(t, format="png", dpi=110), fsync=True)
    return path


def write_sensitivity_csv(path: Path, params, metrics, rho: np.ndarray, overwrite: bool) -> Path:
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["metric", *params])
    for m, row in zip(metrics, rho):
        w.writerow([m, *(f"{v:.4f}" for v in row)])
    fileio.write_atomic(path, lambda t: t.write_text(buf.getvalue()), fsync=True)
    return path


def plot_all(table, meta: dict, out: Path, *, metrics=None, params=None, bins: int = 12,
             overwrite: bool = False) -> list[Path]:
    """Sensitivity CSV + figures for a sweep table; returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = table_columns(table)
    params = list(params or meta["parameters"])
    metrics = list(metrics or default_metrics(cols, meta["experiments"]))
    unknown = [c for c in params + metrics if c not in cols]
    if unknown:
        raise KeyError(f"no column(s) {unknown} in the sweep table; columns are {table.column_names}")
    if not metrics:
        raise ValueError("no metric varies across the sweep; name some with --metrics")
    units = meta.get("units", {})
    lab = lambda c: f"{c} [{units[c]}]" if units.get(c) else c
    out.mkdir(parents=True, exist_ok=True)
    written = []

    rho = spearman_matrix(cols, params, metrics)
    written.append(write_sensitivity_csv(out / "sensitivity.csv", params, metrics, rho, overwrite))
    fig, ax = plt.subplots(figsize=(1.6 + 1.1 * len(params), 1.0 + 0.45 * len(metrics)))
    im = ax.imshow(rho, cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
    ax.set_xticks(range(len(params)), params, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(metrics)), metrics, fontsize=8)
    for (i, j), v in np.ndenumerate(rho):
        ax.text(j, i, "" if math.isnan(v) else f"{v:+.2f}", ha="center", va="center", fontsize=7)
    fig.colorbar(im, ax=ax, label="Spearman rank correlation")
    ax.set_title(f"sensitivity: {meta.get('name', '')}")
    fig.tight_layout()
    written.append(_save(fig, out / "sensitivity.png", overwrite))
    plt.close(fig)

    fig, axes = plt.subplots(len(metrics), len(params), squeeze=False,
                             figsize=(2.8 * len(params), 2.2 * len(metrics)))
    for i, m in enumerate(metrics):
        for j, p in enumerate(params):
            ax = axes[i, j]
            ax.scatter(cols[p], cols[m], s=4, alpha=0.5)
            if i == len(metrics) - 1:
                ax.set_xlabel(lab(p), fontsize=7)
            if j == 0:
                ax.set_ylabel(lab(m), fontsize=7)
            ax.tick_params(labelsize=6)
            ax.set_title(f"rho = {rho[i, j]:+.2f}" if math.isfinite(rho[i, j]) else "", fontsize=7)
    fig.tight_layout()
    written.append(_save(fig, out / "scatter.png", overwrite))
    plt.close(fig)

    if len(params) >= 2:
        pairs = [(a, b) for k, a in enumerate(params) for b in params[k + 1:]]
        for m in metrics:
            ncol = min(3, len(pairs))
            nrow = math.ceil(len(pairs) / ncol)
            fig, axes = plt.subplots(nrow, ncol, squeeze=False, figsize=(4.0 * ncol, 3.3 * nrow))
            for ax, (a, b) in zip(axes.flat, pairs):
                grid, xe, ye = binned_mean(cols[a], cols[b], cols[m], bins)
                im = ax.pcolormesh(xe, ye, grid, shading="flat")
                ax.set_xlabel(lab(a), fontsize=7)
                ax.set_ylabel(lab(b), fontsize=7)
                ax.tick_params(labelsize=6)
                fig.colorbar(im, ax=ax).ax.tick_params(labelsize=6)
            for ax in list(axes.flat)[len(pairs):]:
                ax.axis("off")
            fig.suptitle(f"mean {lab(m)}", fontsize=9)
            fig.tight_layout()
            safe = m.replace(".", "_")
            written.append(_save(fig, out / f"heatmap_{safe}.png", overwrite))
            plt.close(fig)
    return written
