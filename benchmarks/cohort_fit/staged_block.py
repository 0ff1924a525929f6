"""A participant's block refitted from the recipe's start in two stages, the device held at a checkpoint.

Stage A fits the participant's tissue, shoulder and channel delays with its measured set-up (the recipe's
``[fit.measured]`` entries) held at the manifest's values; stage B releases the set-up and goes on from
A's stop.  The question it answers: does a start that stays in the measured set-up's basin end nearer
the truth than the one-stage fit, which moved the set-up while the rest was still far off (seed 2020's
P03, ``README.md``, sessions 20-22)?  Prints the block's cost and the set-up against the generator's
truth at X, at the start and after each stage; ``--json`` writes them.

    .venv/bin/python benchmarks/cohort_fit/staged_block.py --cohort out/c2020 \\
        --checkpoint benchmarks/cohort_fit/checkpoint_session20_seed2020_025.json --participant P03
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import run as cohort_run  # noqa: E402  (benchmarks/cohort_fit/run.py: truth, recipe, start)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cohort", type=Path, default=None, help="a `coexos-id simulate-cohort` folder (default: bundled)")
    ap.add_argument("--checkpoint", type=Path, required=True, help="the device's values (a checkpoint.json)")
    ap.add_argument("--participant", required=True)
    ap.add_argument("--timestep", type=float, default=None, help="the simulation step [s] (default: the recipe's)")
    ap.add_argument("--held-iterations", type=int, default=25, help="stage A's cap")
    ap.add_argument("--iterations", type=int, default=30, help="stage B's cap")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--end-stop-window", type=float, default=None, metavar="S",
                    help="the recipe's end_stop_window_s [s] replaced (0: every sample weighted, as before session 22)")
    args = ap.parse_args(argv)
    if args.cohort is not None:
        cohort_run.DATASET, cohort_run.TRUTH = args.cohort / "dataset", args.cohort / "truth.json"
    from coexos_id.identify import optimize, profile
    from machine_info import describe
    cfg, pb, x_point, block = cohort_run.participant_problem(args.participant, args.timestep, args.checkpoint,
                                                                 args.end_stop_window)
    labels = pb.layout.labels()
    held = {j for j in block.free if labels[j].split("/")[-1] in dict(cfg.measured)}
    truth = cohort_run.truth_by_label(labels)
    shown = [j for j in block.free if j in held or labels[j].endswith("shoulder.l0_m")]
    print(f"machine: {describe()}; {len(pb.trials)} trials; step {cfg.timestep_s * 1e3:g} ms; the device at "
          f"{args.checkpoint}", flush=True)
    t0 = time.perf_counter()
    doc = {"machine": describe(), "checkpoint": str(args.checkpoint), "participant": args.participant,
           "timestep_s": cfg.timestep_s, "truth": {labels[j]: truth.get(labels[j]) for j in shown}, "points": {}}

    def show(tag, u, stage=None):
        from coexos_id.identify.residuals import to_physical
        x = np.asarray(to_physical(u, pb.lo, pb.hi))
        r, _ = pb.evaluate_block(u, block.trials, block.free, False)
        cost = 0.5 * float(r @ r)
        doc["points"][tag] = {"block_cost": cost, "values": {labels[j]: float(x[j]) for j in shown},
                              **({} if stage is None else {"cost_history": stage.history,
                                                            "iterations": stage.iterations, "stop": stage.stop})}
        print(f"{tag}: the block's cost {cost:.6g} ({time.perf_counter() - t0:.0f} s)", flush=True)
        for j in shown:
            t = truth.get(labels[j])
            print(f"    {labels[j]:36s} {x[j]:9.4g}" + ("" if t is None else f"  truth {t:9.4g}  {x[j] / t - 1:+7.2%}"))
        if args.json:
            args.json.write_text(json.dumps(doc, indent=1, allow_nan=False))

    show("X", x_point)
    u = x_point.copy()
    u[block.free] = pb.u0[block.free]                     # the participant at the recipe's start
    show("start", u)
    options = dataclasses.replace(optimize.fit_options(cfg, args.held_iterations), pattern_moves=0)
    stage_a = profile.Block(np.array([j for j in block.free if j not in held], int), block.trials)
    u, st = profile.refit_block(pb, u, stage_a, options, label="stage A (set-up held)")
    show("stage A", u, st)
    u, st = profile.refit_block(pb, u, block, dataclasses.replace(options, iterations=args.iterations),
                                label="stage B (set-up released)")
    show("stage B", u, st)
    return 0


if __name__ == "__main__":
    sys.exit(main())
