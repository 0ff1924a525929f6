"""The bundled cohort fitted with ``fit/default.toml`` to convergence (issue 20).

Device and every participant fitted at once (186 unknowns, 18 trials), the torque offsets and
draw-wire gains profiled.  Printed and written (``--json``): the iterations and why the fit stopped,
the residual RMS per channel against the sensors' noise levels (``experiments/sensors.py``), the
chi-square check, and every fitted value against the generator's truth (``datasets/bundled/truth.json``)
with whether its 95 % interval holds it.  ``--resume`` continues the first stage from the checkpoint
in ``--out`` (a fit longer than one sitting).

    .venv/bin/python benchmarks/cohort_fit/run.py --out /tmp/cohort --json benchmarks/cohort_fit/results.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine_info import describe  # noqa: E402
DATASET = ROOT / "datasets" / "bundled" / "dataset"
TRUTH = ROOT / "datasets" / "bundled" / "truth.json"
RECIPE = ROOT / "fit" / "default.toml"
GOAL_RMS = 0.20          # issue 20: residual RMS within 20 % of the sensors' noise levels


def truth_by_label(labels: list[str]) -> dict[str, float]:
    """The generator's value of every fitted label (``NAME`` of the device, ``PID/NAME``) that it has."""
    doc = json.loads(TRUTH.read_text())
    dev = {n: e["value"] for n, e in doc["device"]["parameters"].items()}
    out = {}
    for lab in labels:                      # device entries are bare names, the rest OWNER/NAME
        owner, name = lab.split("/", 1) if "/" in lab else ("device", lab)
        table = dev if owner == "device" else {n: e["value"] for n, e in
                                               doc["participants"].get(owner, {}).get("parameters", {}).items()}
        if name in table:
            out[lab] = table[name]
    return out


def truth_values(pb, labels: list[str]) -> np.ndarray:
    """The fit's physical values with every parameter and channel delay that the generator has at its value."""
    from coexos_id.identify.residuals import to_physical
    doc = json.loads(TRUTH.read_text())
    truth = truth_by_label(labels)
    x = np.array(to_physical(pb.u0, pb.lo, pb.hi))
    for j, lab in enumerate(labels):
        if lab in truth:
            x[j] = truth[lab]
        elif "/offset." in lab:
            trial, name = lab.split("/offset.")
            x[j] = doc["trials"][trial]["delays_s"]["draw_wire" if name == "draw_wire_s" else "torque"]
    return x


def summarise(result, noise: dict[str, float]) -> dict:
    labels = result.layout.labels()
    truth = truth_by_label(labels)
    lo, hi = result.ci95
    rows = []
    for j, lab in enumerate(labels):
        if lab in truth:
            t = truth[lab]
            rows.append({"label": lab, "fitted": float(result.x[j]), "truth": t,
                         "ci95": [float(lo[j]), float(hi[j])], "covered": bool(lo[j] <= t <= hi[j]),
                         "error_rel": float((result.x[j] - t) / t) if t else None})
    rms = result.residual_rms
    ratio = {k: v / noise["d_mm" if k.startswith("d") else "T_nm"] for k, v in rms.items()}
    return {"iterations": result.iterations, "converged": result.converged, "wall_time_s": result.wall_time_s,
            "cost_history": result.cost_history, "residual_rms": rms, "rms_over_noise": ratio,
            "chi_square": result.chi_square, "uncertainty_stages": {
                k: result.uncertainty.get(k) for k in ("first_stage_iterations", "reweighted_noise", "pattern_moves")},
            "parameters": rows}


def mapped_start(checkpoint: Path, labels: list[str], u0: np.ndarray) -> tuple[np.ndarray, int]:
    """A checkpoint of another recipe as start values of this problem: each label it has at its value, the
    rest at the problem's start (``u0``); returns ``(u, labels taken)``."""
    ck = json.loads(checkpoint.read_text())
    old = dict(zip(ck["labels"], ck["u"]))
    u = np.array([old.get(lab, v) for lab, v in zip(labels, u0)], float)
    return u, sum(lab in old for lab in labels)


def participant_problem(participant: str, timestep_s: float | None, checkpoint: Path,
                        end_stop_window_s: float | None = None):
    """``fit/default.toml``'s problem of one participant's trials of ``DATASET`` (float64 configured), the
    point ``checkpoint`` mapped onto it, and the participant's block -> ``(cfg, problem, u, block)``.
    ``end_stop_window_s``: the recipe's ``end_stop_window_s`` replaced (None: the recipe's)."""
    import dataclasses
    from coexos_id import jaxsetup
    cfg = recipe(timestep_s)
    if end_stop_window_s is not None:
        cfg = dataclasses.replace(cfg, end_stop_window_s=end_stop_window_s)
    jaxsetup.configure(x64=cfg.x64)
    from coexos_id.data import datasets
    from coexos_id.identify import problem, profile
    trials = [t for t in problem.raw_trials_from_dataset(datasets.load(DATASET)) if t.participant == participant]
    if not trials:
        raise SystemExit(f"--participant {participant}: no trials of that participant in {DATASET}")
    pb = problem.build_problem(trials, cfg)
    u, _ = mapped_start(checkpoint, pb.layout.labels(), pb.u0)
    return cfg, pb, u, profile.participant_block(pb.layout, participant)


def recipe(timestep_s: float | None = None, path: Path | None = None):
    """``fit/default.toml`` (or ``path``); with ``timestep_s`` its simulation step replaced, the sample
    interval kept."""
    import dataclasses
    from coexos_id.identify.config import FitConfig
    cfg = FitConfig.load(path or RECIPE)
    if timestep_s is None:
        return cfg
    substeps = round(cfg.timestep_s * cfg.substeps / timestep_s)
    if substeps < 1 or abs(substeps * timestep_s - cfg.timestep_s * cfg.substeps) > 1e-12:
        raise SystemExit(f"--timestep {timestep_s}: must divide the recipe's sample interval "
                         f"{cfg.timestep_s * cfg.substeps:g} s")
    return dataclasses.replace(cfg, timestep_s=timestep_s, substeps=substeps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="the fit's working folder (checkpoint.json)")
    ap.add_argument("--json", type=Path, default=None, help="write the summary here")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.json")
    ap.add_argument("--max-iterations", type=int, default=None)
    ap.add_argument("--cohort", type=Path, default=None,
                    help="a folder of `coexos-id simulate-cohort` (DIR/dataset, DIR/truth.json) instead of the "
                         "bundled cohort: another seed, or the same one simulated at another step")
    ap.add_argument("--timestep", type=float, default=None,
                    help="the fit's simulation step [s] instead of the recipe's (e.g. 0.0005: twice as fast, "
                         "a first pass before the recipe's 0.25 ms)")
    ap.add_argument("--recipe", type=Path, default=None, help="a fit recipe instead of fit/default.toml")
    ap.add_argument("--start-at-truth", action="store_true",
                    help="start at the generator's truth (every unknown the truth has, the channel delays too): "
                         "what the intervals cover when no other basin is nearer")
    ap.add_argument("--start-from", type=Path, default=None,
                    help="start from this checkpoint of another recipe (the labels both have)")
    args = ap.parse_args(argv)
    global DATASET, TRUTH
    if args.cohort is not None:
        DATASET, TRUTH = args.cohort / "dataset", args.cohort / "truth.json"
    from coexos_id import jaxsetup
    cfg = recipe(args.timestep, args.recipe)
    path = (args.recipe or RECIPE).resolve()
    recipe_name = str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)
    if args.max_iterations is not None:
        import dataclasses
        cfg = dataclasses.replace(cfg, max_iterations=args.max_iterations)
    jaxsetup.configure(x64=cfg.x64)
    import logging
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    from coexos_id.data import datasets
    from coexos_id.experiments.sensors import SensorModel
    from coexos_id.identify import problem
    from coexos_id.identify.run import run_fit
    sensors = SensorModel()
    noise = {"d_mm": sensors.draw_wire.noise_sd_m * 1e3, "T_nm": sensors.torque.noise_sd_nm}
    trials = problem.raw_trials_from_dataset(datasets.load(DATASET))
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"machine: {describe()}; {len(trials)} trials of {DATASET}; recipe {recipe_name}, "
          f"step {cfg.timestep_s * 1e3:g} ms", flush=True)
    t0 = time.perf_counter()
    u_start = None
    if args.start_at_truth and args.start_from is not None:
        raise SystemExit("--start-at-truth or --start-from, not both")
    if (args.start_from is not None or args.start_at_truth) and not args.resume:
        pb = problem.build_problem(trials, cfg)
        if args.start_at_truth:
            from coexos_id.identify.residuals import to_unconstrained
            u_start = np.array(to_unconstrained(truth_values(pb, pb.layout.labels()), pb.lo, pb.hi))
            print(f"start: the generator's truth ({TRUTH})", flush=True)
        else:
            u_start, n = mapped_start(args.start_from, pb.layout.labels(), pb.u0)
            print(f"start: {n} of {u_start.size} unknowns from {args.start_from}", flush=True)
    result = run_fit(trials, cfg, checkpoint=args.out / "checkpoint.json", resume=args.resume, progress=False,
                     u_start=u_start)
    doc = summarise(result, noise)
    doc.update(machine=describe(), elapsed_s=time.perf_counter() - t0, noise_levels=noise,
               recipe=recipe_name, timestep_s=cfg.timestep_s, resumed=args.resume, dataset=str(DATASET))
    rows = doc["parameters"]
    print(f"{result.iterations} iterations, {'converged' if result.converged else 'iteration limit'}, "
          f"{doc['elapsed_s']:.0f} s")
    for k, v in doc["residual_rms"].items():
        goal = "ok" if abs(doc["rms_over_noise"][k] - 1) <= GOAL_RMS else "OFF"
        print(f"  {k:6s} {v:8.4f}  ({doc['rms_over_noise'][k]:.2f} x noise, {goal})")
    print(f"chi-square: {result.chi_square.get('verdict')}")
    print(f"covered: {sum(r['covered'] for r in rows)} / {len(rows)}")
    for r in rows:
        print(f"  {r['label']:52s} {r['fitted']:10.4g} [{r['ci95'][0]:10.4g}, {r['ci95'][1]:10.4g}] "
              f"truth {r['truth']:10.4g} {'' if r['covered'] else 'MISS'}")
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1, allow_nan=False, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
