"""Fit report: an HTML page with PNG plots (matplotlib, Agg), written next to params.json.

Plots: measured vs simulated d1-d3 and T1-T5 per trial, d3 against elevation
(hysteresis loops), residual histograms, the parameter table with 95 %
intervals, the correlation matrix and the optimisation trace.
"""

from __future__ import annotations

import html
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from coexos_id.identify.residuals import CHANNELS_D, CHANNELS_T, unit_of


def simulated_channels(result, cfg):
    """Per trial: (t, d_meas, d_sim, T_meas, T_sim) from the final residuals (no extra simulation).

    The simulated readings include the profiled sensor errors; the residuals are unweighted with the
    noise levels the fit ended with (a reweighting stage changes them)."""
    noise = (getattr(result, "uncertainty", {}) or {}).get("reweighted_noise") or {}
    sigma_d = noise.get("displacement_m", cfg.displacement_noise_m)
    sigma_t = noise.get("torque_nm", cfg.torque_noise_nm)
    out = []
    for k, tr in enumerate(result.trials):
        c = tr.columns
        t = np.asarray(c["time_s"]) - c["time_s"][0]
        m = t.size
        d_meas = np.stack([c[n] for n in CHANNELS_D], axis=1)
        t_meas = np.stack([c[n] for n in CHANNELS_T], axis=1)
        r = result.residuals_by_trial[k]
        M = r.size // 8
        rd = r[: M * 3].reshape(M, 3)[:m] * sigma_d
        rt = r[M * 3:].reshape(M, 5)[:m] * sigma_t
        out.append((t, d_meas, d_meas + rd, t_meas, t_meas + rt))
    return out


def write_report(result, cfg, out_dir: Path) -> Path:
    """``out_dir/report.html`` and its PNGs: every trial's channels and loops, the trace, the correlations."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = _trial_figures(result, cfg, out_dir)
    _trace_figure(result, out_dir)
    _correlation_figure(result, out_dir)
    path = out_dir / "report.html"
    path.write_text(_page(result, figs))
    return path


def _trial_figures(result, cfg, out_dir: Path) -> list:
    """Per trial: measured vs simulated channels, and d3 against elevation with the residual histograms."""
    figs = []
    for k, (tr, (t, dm, ds, tm, ts)) in enumerate(zip(result.trials, simulated_channels(result, cfg))):
        fig, ax = plt.subplots(4, 2, figsize=(11, 9), sharex=True)
        for i in range(3):
            a = ax[i, 0]
            a.plot(t, dm[:, i] * 1e3, ".", ms=2, color="0.4", label="measured")
            a.plot(t, ds[:, i] * 1e3, "-", color="C0", label="simulated")
            a.set_ylabel(f"d{i + 1} [mm]")
        ax[0, 0].legend(loc="best", fontsize=8)
        for i in range(5):
            a = ax[i % 4, 1] if i < 4 else ax[3, 0]
            a.plot(t, tm[:, i], ".", ms=2, color="0.4")
            a.plot(t, ts[:, i], "-", color=f"C{i + 1}")
            a.set_ylabel(f"T{i + 1} [N*m]")
        ax[3, 0].set_xlabel("time [s]")
        ax[3, 1].set_xlabel("time [s]")
        fig.suptitle(f"trial {tr.trial_id} (participant {tr.participant}, experiment {tr.experiment})")
        fig.tight_layout()
        name = f"trial_{k:02d}.png"
        fig.savefig(out_dir / name, dpi=90)
        plt.close(fig)
        phi = np.degrees(np.asarray(tr.columns["angle_R2_rad"]))
        fig, a = plt.subplots(1, 2, figsize=(10, 4))
        a[0].plot(phi, dm[:, 2] * 1e3, ".", ms=2, color="0.4", label="measured")
        a[0].plot(phi, ds[:, 2] * 1e3, "-", color="C0", label="simulated")
        a[0].set_xlabel("elevation phi [deg]")
        a[0].set_ylabel("d3 [mm]")
        a[0].set_title("P3 against elevation (hysteresis)")
        a[0].legend(fontsize=8)
        a[1].hist(((ds - dm) * 1e3).ravel(), bins=50, alpha=0.6, label="d [mm]")
        a[1].hist((ts - tm).ravel(), bins=50, alpha=0.6, label="T [N*m]")
        a[1].set_title("residuals")
        a[1].legend(fontsize=8)
        fig.tight_layout()
        loop = f"loop_{k:02d}.png"
        fig.savefig(out_dir / loop, dpi=90)
        plt.close(fig)
        figs.append((tr, name, loop))
    return figs


def _trace_figure(result, out_dir: Path) -> None:
    fig, a = plt.subplots(figsize=(5, 3.5))
    a.semilogy(result.cost_history, "o-")
    a.set_xlabel("iteration")
    a.set_ylabel("cost (0.5 |r|^2)")
    a.set_title("optimisation trace")
    fig.tight_layout()
    fig.savefig(out_dir / "trace.png", dpi=90)
    plt.close(fig)


def _correlation_figure(result, out_dir: Path) -> None:
    labels = result.layout.labels()
    fig, a = plt.subplots(figsize=(8, 7))
    im = a.imshow(result.correlation, vmin=-1, vmax=1, cmap="RdBu_r")
    step = max(1, len(labels) // 40)
    a.set_xticks(range(0, len(labels), step))
    a.set_yticks(range(0, len(labels), step))
    a.set_yticklabels(labels[::step], fontsize=5)
    a.set_xticklabels([str(i) for i in range(0, len(labels), step)], fontsize=5)
    fig.colorbar(im)
    a.set_title("parameter correlations")
    fig.tight_layout()
    fig.savefig(out_dir / "correlation.png", dpi=90)
    plt.close(fig)


def _sensor_table(result) -> str:
    """The sensor errors profiled out per trial (torque offsets, draw-wire gains) as an HTML table."""
    errs = getattr(result, "sensor_errors", {}) or {}
    cols = sorted({(kind, ch) for e in errs.values() for kind, chans in e.items() for ch in chans})
    if not cols:
        return ""
    unit = {"torque_offset_nm": "offset [N*m]", "draw_wire_gain": "gain - 1 [%]"}
    head = "".join(f"<th>{ch} {unit[k]}</th>" for k, ch in cols)
    fmt = lambda k, v: f"{v:+.3f}" if k == "torque_offset_nm" else f"{(v - 1) * 100:+.3f}"
    rows = "".join(f"<tr><td>{html.escape(tid)}</td>" + "".join(f"<td>{fmt(k, e[k][ch])}</td>" for k, ch in cols)
                   + "</tr>" for tid, e in errs.items())
    return (f"<h2>Sensor errors (profiled out per trial, not model parameters)</h2>"
            f"<table><tr><th>trial</th>{head}</tr>{rows}</table>")


def _page(result, figs) -> str:
    """The report's HTML: the summary, the parameter table, the weak directions, the figures."""
    rows = []
    for lab, x, lo, hi in zip(result.layout.labels(), result.x, *result.ci95):
        unit = unit_of(lab.split("/")[-1])
        rows.append(f"<tr><td>{html.escape(lab)}</td><td>{x:.6g}</td><td>[{lo:.4g}, {hi:.4g}]</td>"
                    f"<td>{html.escape(unit)}</td></tr>")
    weak = "".join(
        f"<li>singular value {w['relative']:.2e} of the largest: "
        + ", ".join(f"{html.escape(n)} ({v:+.2f})" for n, v in w["combination"]) + "</li>"
        for w in result.identifiability) or "<li>none: every direction is informed by the data</li>"
    rms = ", ".join(f"{k} {v:.3g}" for k, v in result.residual_rms.items())
    unc = getattr(result, "uncertainty", {}) or {}
    method = {"hac": "a Newey-West (HAC) sandwich over time: residuals are autocorrelated",
              "gauss-newton": "the Gauss-Newton covariance"}.get(unc.get("method"), "the Gauss-Newton covariance")
    if unc.get("jacobian") == "fd":
        method += "; slopes by central differences (jacobian = \"fd\")"
    elif unc.get("fd_jacobians"):
        method += "; slopes by central differences (the cost was rough on the way)"
    trials_html = "".join(
        f"<h3>{html.escape(tr.trial_id)}</h3><img src='{n}'><img src='{lp}'>" for tr, n, lp in figs)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>coexos-id fit report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}}td,th{{padding:2px 8px}}
table{{border-collapse:collapse}}tr:nth-child(even){{background:#f3f3f3}}img{{max-width:100%}}</style></head>
<body><h1>coexos-id fit report</h1>
<p>{len(result.trials)} trial(s), {len(result.layout.participants)} participant(s), {result.layout.size} parameters;
{result.iterations} iteration(s), {'converged' if result.converged else 'NOT converged (iteration limit)'};
wall time {result.wall_time_s:.1f} s.</p>
<p>Residual RMS: {html.escape(rms)}</p>
<p>Against noise alone: {html.escape((getattr(result, "chi_square", {}) or {}).get("verdict", "not computed"))}</p>
{_sensor_table(result)}
<h2>Parameters (95 % intervals from {html.escape(method)})</h2>
<table><tr><th>parameter</th><th>value</th><th>95 % interval</th><th>unit</th></tr>{''.join(rows)}</table>
<h2>Identifiability</h2><p>Weak directions of the Fisher information (relative units):</p><ul>{weak}</ul>
<img src="correlation.png"><img src="trace.png">
<h2>Trials</h2>{trials_html}
</body></html>"""
    return page
