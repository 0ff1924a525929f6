"""The report of a design: predicted intervals against the paper's protocol, weak directions, plots.

Files (``write_report``), in a folder of their own::

    design.json      predicted relative 95 % interval width per parameter (designed, paper's protocol
                     cut to the same budget), the criteria, weak directions, candidates refused by the
                     controller's task check
    report.md        the same in words and a table
    trajectory.png   R1-R5 of the designed session against time, trial by trial, with the conditions
    widths.png       the predicted widths side by side
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coexos_id import fileio
from coexos_id.design.run import DesignResult

JOINT_LABELS = ("R1 plane", "R2 elevation", "R3 rotation", "R4 flexion (180 - alpha)", "R5 pronation")


def design_document(d: DesignResult) -> dict:
    wd, wp = d.designed.relative_width95, d.protocol.relative_width95
    return {
        "format": "coexos-id design", "objective": d.objective, "draws": d.draws, "budget_s": d.paper.duration_s,
        "designed_duration_s": d.session.duration_s, "trials": [t.id for t in d.session.trials],
        "paper_protocol_trials": [t.id for t in d.paper.trials],
        "criterion": {"designed": d.criterion_designed, "paper_protocol": d.criterion_protocol},
        "parameters": [{"name": n, "prior_value": float(v), "width95_relative_designed": float(a),
                        "width95_relative_paper_protocol": float(b)}
                       for n, v, a, b in zip(d.names, d.prior_values, wd, wp)],
        "worst_width95_relative": {"designed": float(wd.max()), "paper_protocol": float(wp.max())},
        "mean_width95_relative": {"designed": float(wd.mean()), "paper_protocol": float(wp.mean())},
        "weak_directions": d.designed.weak_directions(),
        "candidates": d.candidates, "refused_by_task_check": d.refused, "wall_time_s": d.wall_time_s,
    }


def report_markdown(d: DesignResult) -> str:
    doc = design_document(d)
    wd, wp = d.designed.relative_width95, d.protocol.relative_width95
    lines = [f"# {d.session.name}", "", d.session.description, "",
             f"Objective {d.objective} (expected over {d.draws} draws from the prior): "
             f"{d.criterion_designed:.4g} designed, {d.criterion_protocol:.4g} for the paper's protocol cut to "
             f"{d.paper.duration_s:g} s ({', '.join(t.id for t in d.paper.trials)}).", "",
             f"Worst predicted relative 95 % width: {wd.max():.3f} designed, {wp.max():.3f} paper's protocol "
             f"(x{wp.max() / wd.max():.2f}); mean {wd.mean():.3f} vs {wp.mean():.3f} (x{wp.mean() / wd.mean():.2f}).",
             "Predicted at the prior's mean by Gauss-Newton (the fit's own Jacobian, the sensor offsets and "
             "channel delays profiled out, the prior included); a fit's intervals (Newey-West) may be wider.", "",
             "| parameter | prior value | 95 % width / value, designed | paper's protocol | ratio |",
             "|---|---|---|---|---|"]
    for n, v, a, b in zip(d.names, d.prior_values, wd, wp):
        lines.append(f"| {n} | {v:.4g} | {a:.3f} | {b:.3f} | {b / a:.2f} |")
    lines += ["", "## Trials", ""]
    for t in d.session.trials:
        lines.append(f"- `{t.id}`: {t.duration_s:.1f} s, locked {list(t.locked) or 'none'}, strapped {list(t.strapped)}")
    lines += ["", "## Weak directions left (largest predicted variance)", ""]
    for w in doc["weak_directions"]:
        combo = " ".join(f"{c['weight']:+.2f} {c['name']}" for c in w["combination"])
        lines.append(f"- relative sd {w['relative_sd']:.3f}: {combo}")
    if d.refused:
        lines += ["", f"## Candidates refused by the controller's task check ({len(d.refused)})", ""]
        lines += [f"- `{k}`: {'; '.join(v)}" for k, v in d.refused.items()]
    return "\n".join(lines) + "\n"


def _figure():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def plot_trajectory(d: DesignResult, out: Path, dt: float = 0.01) -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(11, 4.5), constrained_layout=True)
    t0 = 0.0
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, tr in enumerate(d.session.trials):
        q, _, _ = tr.reference(dt)
        t = t0 + np.arange(q.shape[0]) * dt
        for j in range(5):
            ax.plot(t, np.degrees(q[:, j]), color=colours[j], lw=1.3, label=JOINT_LABELS[j] if k == 0 else None)
        ax.axvline(t0, color="0.6", lw=0.8)
        ax.text(t0 + 0.2, 150.0, tr.id.split("-", 1)[-1], fontsize=7, va="top", rotation=90)
        t0 = t[-1] + dt
    ax.set_xlabel("session time [s] (trials back to back; locks and straps change between them)")
    ax.set_ylabel("joint angle [deg]")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8, ncol=5)
    ax.set_title(d.session.name, fontsize=10)
    return _save(fig, plt, out)


def plot_widths(d: DesignResult, out: Path) -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(11, 4.5), constrained_layout=True)
    x = np.arange(len(d.names))
    ax.bar(x - 0.2, d.protocol.relative_width95, 0.4, label="paper's protocol, same duration")
    ax.bar(x + 0.2, d.designed.relative_width95, 0.4, label="designed session")
    ax.set_yscale("log")
    ax.set_xticks(x, [n.replace("tissue.", "").replace("_n_per_m", "") for n in d.names], rotation=60,
                  ha="right", fontsize=7)
    ax.set_ylabel("predicted 95 % interval width / value")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    return _save(fig, plt, out)


def _save(fig, plt, out: Path) -> Path:
    try:
        fileio.write_atomic(out, lambda tmp: fig.savefig(tmp, dpi=110, metadata={"Software": None}), suffix=".png")
    finally:
        plt.close(fig)
    return out


def write_report(d: DesignResult, folder: Path) -> dict[str, Path]:
    """Write the report's files into ``folder`` (created); returns {what: path}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    doc = design_document(d)
    out = {"design": fileio.write_json_atomic(folder / "design.json", doc),
           "report": fileio.write_atomic(folder / "report.md",
                                         lambda tmp: tmp.write_text(report_markdown(d), encoding="utf-8"),
                                         suffix=".md"),
           "trajectory": plot_trajectory(d, folder / "trajectory.png"),
           "widths": plot_widths(d, folder / "widths.png")}
    return out

