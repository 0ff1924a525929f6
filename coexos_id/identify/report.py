"""Fit report: an HTML page with PNG plots (matplotlib, Agg), written next to params.json.

The page opens with what was fitted and how it ended: the inputs (dataset, recipe, prior, trials),
the package versions and the date (:func:`provenance`), convergence in plain words. Plots: measured
vs simulated d1-d3 and T1-T5 per trial, d3 against elevation (hysteresis loops), the residual
histograms (displacements in mm and torques in N*m, each on its own axis), the parameter table with
95 % intervals, the correlation matrix (short names) and the optimisation trace (whole iterations).
"""

from __future__ import annotations

import dataclasses
import datetime
import html
import platform
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from coexos_id import fileio
from coexos_id.identify.residuals import CHANNELS_D, CHANNELS_T, unit_of

VERSIONS_OF = ("coexos-id", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "scipy", "optax", "matplotlib")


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


def file_names(result) -> list[str]:
    """The files :func:`write_report` writes into its folder."""
    n = len(result.trials)
    return (["report.html", "trace.png", "correlation.png"] + [f"trial_{k:02d}.png" for k in range(n)]
            + [f"loop_{k:02d}.png" for k in range(n)])


def provenance(inputs: dict | None = None) -> dict:
    """What a fit's outputs record of how they were made: ``inputs`` (dataset, recipe, prior, command;
    as the caller names them), the date (UTC), Python and the versions of the packages that compute."""
    from importlib import metadata
    versions = {}
    for name in VERSIONS_OF:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return {"inputs": {k: str(v) for k, v in (inputs or {}).items() if v is not None},
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "python": platform.python_version(), "versions": versions}


def write_report(result, cfg, out_dir: Path, *, about: dict | None = None) -> Path:
    """``out_dir/report.html`` and its PNGs (:func:`file_names`): every trial's channels and loops, the
    trace, the correlations; ``about``: :func:`provenance` (made here if not given)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = _trial_figures(result, cfg, out_dir)
    _trace_figure(result, out_dir)
    _correlation_figure(result, out_dir)
    path = out_dir / "report.html"
    page = _page(result, cfg, figs, about or provenance())
    fileio.write_atomic(path, lambda tmp: Path(tmp).write_text(page, encoding="utf-8"), suffix=".html")
    return path


def _save(fig, path: Path) -> None:
    fileio.write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=90), suffix=".png")
    plt.close(fig)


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
        _save(fig, out_dir / name)
        loop = f"loop_{k:02d}.png"
        _save(_loop_figure(tr, dm, ds, tm, ts), out_dir / loop)
        figs.append((tr, name, loop))
    return figs


def _loop_figure(tr, dm, ds, tm, ts):
    """d3 against elevation, and the residuals: displacements [mm] and torques [N*m] on separate axes."""
    phi = np.degrees(np.asarray(tr.columns["angle_R2_rad"]))
    fig, a = plt.subplots(1, 3, figsize=(13, 4))
    a[0].plot(phi, dm[:, 2] * 1e3, ".", ms=2, color="0.4", label="measured")
    a[0].plot(phi, ds[:, 2] * 1e3, "-", color="C0", label="simulated")
    a[0].set_xlabel("elevation phi [deg]")
    a[0].set_ylabel("d3 [mm]")
    a[0].set_title("P3 against elevation (hysteresis)")
    a[0].legend(fontsize=8)
    for ax, res, what, unit in ((a[1], (ds - dm) * 1e3, "d", "mm"), (a[2], ts - tm, "T", "N*m")):
        for i in range(res.shape[1]):
            ax.hist(res[:, i], bins=50, histtype="step", label=f"{what}{i + 1}")
        ax.set_xlabel(f"simulated - measured [{unit}]")
        ax.set_ylabel("samples")
        ax.set_title(f"residuals {what}1-{what}{res.shape[1]} [{unit}]")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _trace_figure(result, out_dir: Path) -> None:
    fig, a = plt.subplots(figsize=(5, 3.5))
    a.semilogy(np.arange(len(result.cost_history)), result.cost_history, "o-")
    a.xaxis.set_major_locator(MaxNLocator(integer=True))
    a.set_xlabel("iteration (0 = start)")
    a.set_ylabel("cost (0.5 |r|^2)")
    a.set_title("optimisation trace")
    fig.tight_layout()
    _save(fig, out_dir / "trace.png")


_UNIT_SUFFIX = re.compile(r"(_(?:n|nm|m|m2|kg|s|rad|per))+$")
_SHORT = (("tissue.", ""), ("upper_arm.", "UA "), ("forearm.", "FA "), ("shoulder.", ""), ("geometry.", ""),
          ("offset.", "delay "), ("hysteresis_", "hyst "), ("arm.", ""))


def short_label(label: str) -> str:
    """A fitted name short enough for a plot's axis: ``sliders.P3.stiffness_n_per_m`` -> ``P3 stiffness``,
    ``p01/tissue.upper_arm.elastic_n_per_m`` -> ``p01: UA elastic`` (the table keeps the full names)."""
    owner, _, name = label.rpartition("/")
    name = _UNIT_SUFFIX.sub("", name)
    for group in ("sliders.", "drives."):
        if name.startswith(group):
            name = name[len(group):].replace(".", " ", 1)
    for long, short in _SHORT:
        name = name.replace(long, short)
    return f"{owner}: {name}" if owner else name


def _correlation_figure(result, out_dir: Path) -> None:
    labels = [short_label(x) for x in result.layout.labels()]
    n = len(labels)
    side = min(16.0, 4.0 + 0.18 * n)
    fig, a = plt.subplots(figsize=(side + 1.5, side))
    im = a.imshow(result.correlation, vmin=-1, vmax=1, cmap="RdBu_r")
    step = max(1, n // 80)
    ticks = range(0, n, step)
    size = max(4.0, min(9.0, 420.0 / max(n, 1)))
    a.set_xticks(ticks)
    a.set_yticks(ticks)
    a.set_xticklabels([labels[i] for i in ticks], fontsize=size, rotation=60, ha="right", rotation_mode="anchor")
    a.set_yticklabels([labels[i] for i in ticks], fontsize=size)
    fig.colorbar(im, fraction=0.046, pad=0.04, label="correlation")
    a.set_title("parameter correlations")
    fig.tight_layout()
    _save(fig, out_dir / "correlation.png")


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


def convergence_text(result, cfg) -> str:
    """How the optimisation ended, in plain words: converged, or stopped at the iteration limit (and what
    that means for the values and what to do)."""
    h = [float(c) for c in result.cost_history]
    change = f"; cost {h[0]:.4g} -> {h[-1]:.4g}" if h else ""
    last = (h[-2] - h[-1]) / h[-2] if len(h) > 1 and h[-2] > 0 else None
    if result.converged:
        return (f"Converged after {result.iterations} iteration(s): another step would lower the cost by less "
                f"than the tolerance ({cfg.tolerance:g} of it){change}.")
    step = f"the last iteration lowered the cost by {last:.2g} of it, " if last is not None else ""
    return (f"Not converged: the fit stopped at its iteration limit (max_iterations = {cfg.max_iterations}, "
            f"{result.iterations} iteration(s) done) before the cost settled{change}; {step}the tolerance is "
            f"{cfg.tolerance:g}. The values are the best found so far and the intervals are those at that point; "
            f"to go on, run the fit again with --resume (it continues from checkpoint.json) or a larger "
            f"--max-iterations.")


def _inputs_html(result, cfg, about: dict) -> str:
    """What was fitted (inputs, trials), with what (versions) and when, and the recipe's settings."""
    inputs = dict(about.get("inputs") or {})
    inputs.setdefault("dataset", "not recorded (written by a library call; `coexos-id fit` records it)")
    inputs.setdefault("recipe", "not recorded (the settings are listed below)")
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in inputs.items())
    trials = "".join(
        f"<tr><td>{html.escape(t.trial_id)}</td><td>{html.escape(t.participant)}</td><td>{html.escape(t.experiment)}</td>"
        f"<td>{len(t.columns['time_s'])}</td><td>{float(t.columns['time_s'][-1] - t.columns['time_s'][0]):.2f}</td></tr>"
        for t in result.trials)
    vers = ", ".join(f"{html.escape(k)} {html.escape(v)}" for k, v in (about.get("versions") or {}).items())
    settings = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(repr(v))}</td></tr>"
                       for k, v in dataclasses.asdict(cfg).items())
    return (f"<h2>Inputs</h2><table>{rows}</table>"
            f"<table><tr><th>trial</th><th>participant</th><th>experiment</th><th>samples</th><th>duration [s]</th>"
            f"</tr>{trials}</table>"
            f"<p>Made {html.escape(about.get('date', '?'))} with Python {html.escape(about.get('python', '?'))}; "
            f"{vers}.</p>"
            f"<details><summary>Recipe settings (as the fit ran them)</summary><table>{settings}</table></details>")


def _page(result, cfg, figs, about: dict) -> str:
    """The report's HTML: how the fit ended, its inputs, the parameter table, the weak directions, the figures."""
    rows = []
    profiled = (getattr(result, "uncertainty", {}) or {}).get("profile", {})
    for lab, x, lo, hi in zip(result.layout.labels(), result.x, *result.ci95):
        unit = unit_of(lab.split("/")[-1])
        how = ""
        if "profile" in profiled.get(lab, {}):
            p = profiled[lab]
            how = (f" profile likelihood{' (open)' if any(p['open']) else ''}; linear "
                   f"[{p['linear'][0]:.4g}, {p['linear'][1]:.4g}]")
        rows.append(f"<tr><td>{html.escape(lab)}</td><td>{x:.6g}</td><td>[{lo:.4g}, {hi:.4g}]{html.escape(how)}</td>"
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
    inputs = about.get("inputs") or {}
    title = f" of {html.escape(Path(inputs['dataset']).name)}" if "dataset" in inputs else ""
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>coexos-id fit report{title}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}}td,th{{padding:2px 8px;text-align:left}}
table{{border-collapse:collapse;margin-bottom:8px}}tr:nth-child(even){{background:#f3f3f3}}img{{max-width:100%}}</style>
</head><body><h1>coexos-id fit report{title}</h1>
<p><b>{html.escape(convergence_text(result, cfg))}</b></p>
<p>{len(result.trials)} trial(s), {len(result.layout.participants)} participant(s), {result.layout.size} parameters;
wall time {result.wall_time_s:.1f} s.</p>
<p>Residual RMS: {html.escape(rms)}</p>
<p>Against noise alone: {html.escape((getattr(result, "chi_square", {}) or {}).get("verdict", "not computed"))}</p>
{_inputs_html(result, cfg, about)}
{_sensor_table(result)}
<h2>Parameters (95 % intervals from {html.escape(method)})</h2>
<table><tr><th>parameter</th><th>value</th><th>95 % interval</th><th>unit</th></tr>{''.join(rows)}</table>
<h2>Identifiability</h2><p>Weak directions of the Fisher information (relative units):</p><ul>{weak}</ul>
<img src="correlation.png"><img src="trace.png">
<h2>Trials</h2>{trials_html}
</body></html>"""
    return page
