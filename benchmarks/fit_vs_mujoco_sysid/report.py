"""Printing the two tables: per-parameter estimates and intervals, then the side-by-side figures."""

from __future__ import annotations

import numpy as np


def machine(info: dict) -> None:
    print("\n== machine")
    for k, v in info.items():
        print(f"  {k:22s} {v}")


def estimates(title: str, names, truth, initial, rows: dict) -> None:
    """One line per parameter: truth, start, then each side's estimate, relative error and 95 % interval."""
    print(f"\n== {title}")
    hdr = f"{'parameter':34s} {'truth':>9s} {'initial':>9s}" + "".join(
        f" | {k[:14]:>14s} {'err':>7s} {'95% CI':>21s}" for k in rows)
    print(hdr)
    print("-" * len(hdr))
    for i, n in enumerate(names):
        line = f"{n:34s} {truth[i]:9.4g} {initial[i]:9.4g}"
        for res in rows.values():
            ci = f"[{res['ci_lo'][i]:.4g}, {res['ci_hi'][i]:.4g}]"
            line += f" | {res['x'][i]:14.5g} {100 * res['rel_error'][i]:6.2f}% {ci:>21s}"
        print(line)


def side_by_side(rows: dict, keys) -> None:
    """``keys``: (label, result key) pairs; one column per side."""
    print(f"{'':34s}" + "".join(f" {k[:22]:>22s}" for k in rows))
    for label, key in keys:
        vals = []
        for res in rows.values():
            v = res.get(key, np.nan)
            if key == "ci_covers_truth":
                v = f"{int(np.sum(v))} / {len(v)}"
            vals.append(f" {v:>22.6g}" if isinstance(v, (int, float, np.floating, np.integer))
                        else f" {str(v).removeprefix('Terminated after ')[:22]:>22s}")
        print(f"{label:34s}" + "".join(vals))


def table1(t1: dict) -> None:
    cfg = t1["problem"]
    rows = {"mujoco.sysid": t1["mujoco_sysid"], "coexos native": t1["coexos_native"]}
    rows.update({label: t1[k] for k, label in (("coexos_native_forward", "coexos fwd (exp.)"),
                                               ("coexos_mjx", "coexos MJX")) if k in t1})
    print(f"\n== Table 1 problem: bare MJCF, {cfg['participants']} participant(s) x {cfg['horizon_s']} s at "
          f"{cfg['dt_s'] * 1e3:g} ms ({cfg['steps_per_trial']} steps/trial), noise {cfg['noise_m'] * 1e3:g} mm, "
          f"{len(cfg['parameters'])} parameters, {cfg['residuals']} residuals, {t1['repeats']} repeat(s)")
    estimates("Table 1 estimates", [p["name"] for p in cfg["parameters"]], [p["truth"] for p in cfg["parameters"]],
              [p["initial"] for p in cfg["parameters"]], rows)
    print("\n== Table 1 side by side (wall times: median and min over the repeats)")
    side_by_side(rows, [("wall time, median [s]", "wall_s_median"), ("wall time, min [s]", "wall_s_min"),
                        ("  optimisation, median [s]", "optimize_s_median"), ("iterations", "iterations"),
                        ("rollouts", "rollouts"), ("spec compiles", "compiles"),
                        ("final cost 0.5|r|^2", "cost"), ("max relative error", "max_rel_error"),
                        ("CIs covering truth", "ci_covers_truth"), ("stop", "termination")])
    for k, v in t1["ratios"].items():
        print(f"  {k}: {v:.3f}")


def table2(t2: dict) -> None:
    cfg = t2["problem"]
    rows = {"mujoco.sysid": t2["mujoco_sysid"], "coexos-id fit": t2["coexos_id"]}
    print(f"\n== Table 2 problem: full coexos model (plugin), experiments {', '.join(cfg['experiments'])}, "
          f"{cfg['steps_per_trial']} steps/trial at {cfg['dt_s'] * 1e3:g} ms, {len(cfg['parameters'])} parameters, "
          f"{cfg['residuals']} residuals; cost at the start {cfg['cost_at_start']:.6g}, at the truth "
          f"{cfg['cost_at_truth']:.6g}")
    estimates("Table 2 estimates", [p["name"] for p in cfg["parameters"]], [p["truth"] for p in cfg["parameters"]],
              [p["initial"] for p in cfg["parameters"]], rows)
    print("\n== Table 2 side by side")
    side_by_side(rows, [("wall time, median [s]", "wall_s_median"), ("iterations", "iterations"),
                        ("rollouts", "rollouts"), ("spec compiles", "compiles"),
                        ("final cost 0.5|r|^2", "cost"), ("max relative error", "max_rel_error"),
                        ("CIs covering truth", "ci_covers_truth"), ("stop", "termination")])
    for k, v in t2["ratios"].items():
        print(f"  {k}: {v:.3f}")
