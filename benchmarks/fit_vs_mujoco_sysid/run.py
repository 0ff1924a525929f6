"""coexos-id against mujoco.sysid, in one process, on two identification problems (README.md).

    .venv/bin/python benchmarks/fit_vs_mujoco_sysid/run.py [--table 1|2|both] [--json results.json]

* Table 1 (``problem.py``, ``bare.py``): the bare-MJCF slider problem both tools can express
  (stiffness, damping, frictionloss of P3 and P4; cuff payloads instead of the arm).  mujoco.sysid
  (``optimize(optimizer="mujoco")``, forward differences, the spec recompiled per evaluation)
  against coexos-id's Levenberg-Marquardt loop on C MuJoCo the way ``coexos-id fit`` runs on a CPU
  (native engine: parameters written into pooled models, every perturbed set x trial a lane of one
  ``mujoco.rollout`` call, the fit's batched central differences).  Same objective, same start,
  same bounds; ``--repeat`` interleaved runs, medians reported.  Also a forward-difference variant
  of coexos-id (an experiment: not what the fit does) and, with ``--mjx``, the old MJX row.
* Table 2 (``plugin.py``, ``plugin_fits.py``): the FULL coexos model through the plugin
  ``coexos.physics`` -- slider spring, Coulomb friction and viscosity, the upper-arm tissue's
  elasticity, the girdle's rest length -- on Experiments I and III simulated at a known truth:
  mujoco.sysid with ``Parameter`` modifiers on the plugin's numeric field against ``run_fit``
  (``coexos-id fit``) on the native engine, both on the fit's residual.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent.parent))

import common
import report


def _aggregate(runs: list[dict], truth) -> dict:
    """The first run's results with the wall times of all (median, min) and each run's outcome (``runs``)."""
    res = common.summarize(runs[0], truth)
    walls = [r["wall_s"] for r in runs]
    res["runs"] = [{k: s[k] for k in ("wall_s", "iterations", "cost", "max_rel_error", "x")}
                   for s in (common.summarize(r, truth) for r in runs)]
    res.update(wall_s_all=walls, wall_s_median=statistics.median(walls), wall_s_min=min(walls),
               optimize_s_median=statistics.median([r.get("optimize_s", np.nan) for r in runs]))
    return res


def table1(args) -> dict:
    import bare
    import problem as PB
    specs = PB.parameter_specs()
    truth_model = PB.bare_spec().compile()
    trials = PB.make_trials(truth_model, args.participants, args.horizon_s, args.speed_deg_s, args.noise_m,
                            args.seed, nthread=args.threads)
    truth = [p.truth for p in specs]
    cfg = {"participants": args.participants, "horizon_s": args.horizon_s, "speed_deg_s": args.speed_deg_s,
           "dt_s": truth_model.opt.timestep, "steps_per_trial": int(trials[0].ctrl.shape[0] - 1),
           "noise_m": args.noise_m, "seed": args.seed, "max_iter": args.max_iter, "cost_rtol": args.cost_rtol,
           "fd_step": args.fd_step, "threads": args.threads,
           "residuals": int(sum(t.sensor.size for t in trials)),
           "trials": [{"name": t.name, "elbow_deg": t.elbow_deg, "speed_deg_s": t.speed_deg_s} for t in trials],
           "parameters": [{"name": p.name, "truth": p.truth, "initial": p.initial, "lo": p.lo, "hi": p.hi}
                          for p in specs]}
    print(f"Table 1: {len(trials)} trial(s), {len(specs)} parameters, {args.repeat} repeat(s)", flush=True)
    runs = {"mujoco_sysid": [], "coexos_native": [], "coexos_native_forward": []}
    for rep in range(args.repeat):
        if not args.skip_sysid:
            runs["mujoco_sysid"].append(bare.run_sysid(trials, specs, args.threads, args.max_iter,
                                                       args.sysid_residual == "batched"))
        for key, scheme in (("coexos_native", "central"), ("coexos_native_forward", "forward")):
            runs[key].append(bare.run_coexos_native(trials, specs, args.threads, args.max_iter, args.cost_rtol,
                                                    args.fd_step, scheme))
        print(f"  repeat {rep + 1}: " + ", ".join(f"{k} {v[-1]['wall_s']:.3f} s" for k, v in runs.items() if v),
              flush=True)
    if args.skip_sysid:
        runs["mujoco_sysid"] = [common.skipped(len(specs))]
    out = {"problem": cfg, "repeats": args.repeat, **{k: _aggregate(v, truth) for k, v in runs.items()}}
    if args.mjx:
        import bare_mjx
        mjx_res = common.summarize(bare_mjx.run_mjx(trials, specs, args.max_iter, args.jacobian, args.cost_rtol),
                                   truth)
        mjx_res.update(wall_s_median=mjx_res["wall_s"], wall_s_min=mjx_res["wall_s"],
                       optimize_s_median=mjx_res["optimize_s"])
        out["coexos_mjx"] = mjx_res
    sy = out["mujoco_sysid"]
    out["ratios"] = {f"wall_{k}_over_sysid_median": out[k]["wall_s_median"] / sy["wall_s_median"]
                     for k in ("coexos_native", "coexos_native_forward", "coexos_mjx") if k in out}
    out["ratios"]["max_error_coexos_native_over_sysid"] = (out["coexos_native"]["max_rel_error"]
                                                          / max(sy["max_rel_error"], 1e-300))
    return out


def table2(args) -> dict:
    import plugin as PL
    import plugin_fits as PF

    from coexos_id.identify import residuals
    fit_cfg, sim, raw, pb, targets, x0, x_truth = PF.setup(args.plugin_seconds, args.max_iter, args.cost_rtol)
    x0 = x0 * (1.0 + args.start_shift)
    u_start = residuals.to_unconstrained(x0, pb.lo, pb.hi) if args.start_shift else None
    names = [t.name for t in targets]
    cfg = {"experiments": list(PL.EXPERIMENTS), "dt_s": sim.dt, "substeps": sim.substeps,
           "cost_at_start": pb.cost(), "cost_at_truth": pb.cost(residuals.to_unconstrained(x_truth, pb.lo, pb.hi)),
           "steps_per_trial": int(pb.batch.q_ref.shape[1]), "samples_per_trial": int(pb.batch.t_meas.shape[1]),
           "noise_d_m": PL.NOISE_D_M, "noise_t_nm": PL.NOISE_T_NM, "max_iter": args.max_iter,
           "start_shift": args.start_shift, "tolerance": args.cost_rtol, "threads": args.threads, "fd_step": fit_cfg.fd_step,
           "intervals_coexos": fit_cfg.intervals, "residuals": int(pb.batch.t_meas.size * 8),
           "targets": [{"name": t.name, "coexos_params_slots": list(t.slots),
                        "model_fields": [list(a) for a in t.attributes]} for t in targets],
           "parameters": [{"name": n, "truth": float(xt), "initial": float(xi), "lo": float(lo), "hi": float(hi)}
                          for n, xt, xi, lo, hi in zip(names, x_truth, x0, pb.lo, pb.hi)]}
    print(f"Table 2: {len(raw)} trials x {cfg['steps_per_trial']} steps, {len(names)} parameters", flush=True)
    runs = {"mujoco_sysid": [], "coexos_id": []}
    for rep in range(args.plugin_repeat):
        if not args.skip_sysid:
            runs["mujoco_sysid"].append(PF.run_sysid(pb, targets, x0, x_truth, args.threads, args.max_iter))
        runs["coexos_id"].append(PF.run_coexos(raw, fit_cfg, sim, u_start))
        print(f"  repeat {rep + 1}: " + ", ".join(f"{k} {v[-1]['wall_s']:.1f} s" for k, v in runs.items() if v),
              flush=True)
    if args.skip_sysid:
        runs["mujoco_sysid"] = [common.skipped(len(names))]
    out = {"problem": cfg, "repeats": args.plugin_repeat, **{k: _aggregate(v, x_truth) for k, v in runs.items()}}
    sy, co = out["mujoco_sysid"], out["coexos_id"]
    out["ratios"] = {"wall_coexos_over_sysid_median": co["wall_s_median"] / sy["wall_s_median"],
                     "max_error_coexos_over_sysid": co["max_rel_error"] / max(sy["max_rel_error"], 1e-300)}
    return out


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table", choices=("1", "2", "both"), default="both")
    ap.add_argument("--participants", type=int, default=1, help="Table 1: trials sharing the sliders (default 1)")
    ap.add_argument("--horizon-s", type=float, default=1.5,
                    help="Table 1: seconds per trial (default 1.5; the whole cycle is ~6.1 s at 45 deg/s)")
    ap.add_argument("--speed-deg-s", type=float, default=45.0, help="Table 1: mean elevation speed (default 45)")
    ap.add_argument("--noise-m", type=float, default=2e-4, help="Table 1: sensor noise std [m] (default 0.2 mm)")
    ap.add_argument("--seed", type=int, default=0, help="Table 1: noise seed")
    ap.add_argument("--repeat", type=int, default=5, help="Table 1: interleaved runs of each side (default 5)")
    ap.add_argument("--plugin-seconds", type=float, default=None,
                    help="Table 2: cut each trial to this (default: whole, 4.2 s)")
    ap.add_argument("--start-shift", type=float, default=0.0,
                    help="Table 2: both tools start at the start values x (1 + this), e.g. 1e-15 (default 0)")
    ap.add_argument("--plugin-repeat", type=int, default=1, help="Table 2: runs of each side (default 1)")
    ap.add_argument("--max-iter", type=int, default=50, help="iteration cap for both solvers")
    ap.add_argument("--cost-rtol", type=float, default=1e-6,
                    help="coexos-id's tolerance (relative cost decrease / predicted fall; default 1e-6)")
    ap.add_argument("--fd-step", type=float, default=1e-2,
                    help="Table 1: coexos-id's finite-difference step, unconstrained units (FitConfig.fd_step)")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="rollout threads of both tools (all cores)")
    ap.add_argument("--sysid-residual", choices=("batched", "per-trial"), default="batched",
                    help="Table 1: batched = all trials in one mujoco.rollout call; per-trial = build_residual_fn")
    ap.add_argument("--mjx", action="store_true", help="Table 1: add the MJX row (minutes on a CPU)")
    ap.add_argument("--jacobian", choices=("auto", "vmap", "vmap-trials", "loop", "fd", "fd-batch"), default="auto",
                    help="the MJX row's Jacobians (bare_mjx.py; auto: fd on a CPU, vmap on an accelerator)")
    ap.add_argument("--skip-sysid", action="store_true", help="run coexos-id only")
    ap.add_argument("--json", type=Path, help="write the results here (atomically)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.json is not None and args.json.exists() and not args.overwrite:
        print(f"error: {args.json} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    if min(args.participants, args.repeat, args.plugin_repeat, args.threads) < 1 or args.horizon_s <= 0 \
            or args.noise_m < 0:
        print("error: need --participants, --repeat, --plugin-repeat, --threads >= 1, --horizon-s > 0, "
              "--noise-m >= 0", file=sys.stderr)
        return 2
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)      # the fit's parameters in float64 (its recipe's default)
    import coexos_id.identify.run  # noqa: F401  (imports outside the timings)
    if not args.skip_sysid:
        common.import_sysid()
    info = common.machine_info()
    out = {"format": "coexos-id/bench-fit-vs-mujoco-sysid", "version": 2, "machine": info}
    if args.table in ("1", "both"):
        out["table1"] = table1(args)
    if args.table in ("2", "both"):
        out["table2"] = table2(args)
    info["loadavg_after_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    report.machine(info)
    if "table1" in out:
        report.table1(out["table1"])
    if "table2" in out:
        report.table2(out["table2"])
    if args.json is not None:
        from coexos_id import fileio
        fileio.write_json_atomic(args.json, common.to_jsonable(out))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
