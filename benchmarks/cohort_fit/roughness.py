"""Where a participant's block cost is rough at a checkpoint: each entry moved by +-eps, and the samples that move.

A smooth cost changes by ``eps * slope`` (opposite signs on the two sides) for a small enough step; a
cost that jumps rises or falls by a fixed amount whatever the step.  For every entry of the participant's
block (its parameters and its trials' channel delays) this prints the change of the block's cost on both
sides next to the central-difference slope's prediction, flags the entries whose change exceeds
``--flag`` on either side, and for the roughest entries names the samples (trial, channel, sample, time)
that carry most of the change, with the distance to the nearest arrival of a slider at an end stop in the
measured draw wires (``--near-stop``: that many samples around an arrival are counted as "at a stop").
The problem is the recipe's with every sample weighted (``end_stop_window_s = 0``).  ``--mask-stops K``
gives the torque channels zero weight within K samples of each arrival and scans again (the diagnostic of
``README.md``, session 22; the recipe's ``end_stop_window_s`` leaves out every channel there).

    .venv/bin/python benchmarks/cohort_fit/roughness.py --cohort out/c2020 \\
        --checkpoint benchmarks/cohort_fit/checkpoint_session20_seed2020_025.json --participant P03
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import run as cohort_run  # noqa: E402  (benchmarks/cohort_fit/run.py: recipe, start)

N_DRAW_WIRES, N_TORQUES = 3, 5


def sample_name(k: int, n_samples: int) -> tuple[str, int]:
    """A trial's residual index -> (channel, sample): d1-d3 of every sample first, then T1-T5."""
    if k < N_DRAW_WIRES * n_samples:
        return f"d{k % N_DRAW_WIRES + 1}", k // N_DRAW_WIRES
    k -= N_DRAW_WIRES * n_samples
    return f"T{k % N_TORQUES + 1}", k // N_TORQUES


def scan(pb, block, u, eps: float, flag: float) -> list[dict]:
    """Each entry of ``block`` moved by +-``eps`` (unconstrained): the block cost's changes and the slope's."""
    r, J = pb.evaluate_block(u, block.trials, block.free, True)
    c0, g = 0.5 * float(r @ r), J.T @ r
    labels, rows = pb.layout.labels(), []
    for i, j in enumerate(block.free):
        sides = []
        for s in (eps, -eps):
            v = u.copy()
            v[j] += s
            r1, _ = pb.evaluate_block(v, block.trials, block.free, False)
            sides.append(0.5 * float(r1 @ r1) - c0 if np.all(np.isfinite(r1)) else float("inf"))
        rows.append({"entry": int(j), "label": labels[j], "plus": sides[0], "minus": sides[1],
                     "slope_prediction": eps * float(g[i]), "rough": max(map(abs, sides)) > flag})
    return rows


def carriers(pb, u, r0, j: int, eps: float, arrivals: dict, top: int = 4) -> list[str]:
    """The samples whose cost moves most when entry ``j`` moves by ``eps`` (``r0``: the residuals by trial at
    ``u``), with their distance to an arrival."""
    v = u.copy()
    v[j] += eps
    _, _, r1 = pb.evaluate(v, None)
    dc = 0.5 * (np.asarray(r1) ** 2 - np.asarray(r0) ** 2)
    n_samples = dc.shape[1] // (N_DRAW_WIRES + N_TORQUES)
    out = []
    for f in np.argsort(-np.abs(dc).ravel())[:top]:
        t, k = divmod(int(f), dc.shape[1])
        channel, sample = sample_name(k, n_samples)
        near = [sample - a for a in arrivals[t]]
        to_stop = f", {min(near, key=abs):+d} samples from a stop arrival" if near else ""
        out.append(f"{pb.trials[t].trial_id} {channel} sample {sample} ({dc.ravel()[f]:+.3g}{to_stop})")
    return out


def report(pb, block, u, args, arrivals, title: str) -> None:
    t0 = time.perf_counter()
    rows = scan(pb, block, u, args.eps, args.flag)
    print(f"\n{title}: each entry +-{args.eps:g} (unconstrained); change of the block's cost ({time.perf_counter() - t0:.0f} s)")
    print(f"{'entry':48s} {'+eps':>10s} {'-eps':>10s} {'slope x eps':>12s}")
    for row in rows:
        print(f"{row['label']:48s} {row['plus']:+10.4g} {row['minus']:+10.4g} {row['slope_prediction']:+12.3g}"
              + ("  ROUGH" if row["rough"] else ""))
    rough = sorted((r for r in rows if r["rough"]), key=lambda r: -max(abs(r["plus"]), abs(r["minus"])))
    print(f"{len(rough)} of {len(rows)} entries change by more than {args.flag:g} on a side")
    r0 = pb.evaluate(u, None)[2] if rough else None
    for row in rough[:args.explain]:
        print(f"  {row['label']}: " + "; ".join(carriers(pb, u, r0, row["entry"], args.eps, arrivals)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cohort", type=Path, default=None, help="a `coexos-id simulate-cohort` folder (default: bundled)")
    ap.add_argument("--checkpoint", type=Path, required=True, help="the point (a checkpoint.json)")
    ap.add_argument("--participant", required=True)
    ap.add_argument("--timestep", type=float, default=None, help="the simulation step [s] (default: the recipe's)")
    ap.add_argument("--eps", type=float, default=1e-5)
    ap.add_argument("--flag", type=float, default=0.05, help="a change above this on either side is rough")
    ap.add_argument("--explain", type=int, default=3, help="name the samples of this many of the roughest entries")
    ap.add_argument("--mask-stops", type=int, default=None, metavar="K",
                    help="then scan again with the torques zero-weighted within K samples of every stop arrival")
    args = ap.parse_args(argv)
    if args.cohort is not None:
        cohort_run.DATASET, cohort_run.TRUTH = args.cohort / "dataset", args.cohort / "truth.json"
    from machine_info import describe
    from coexos_id.identify.prepare import end_stop_arrivals
    cfg, pb, u, block = cohort_run.participant_problem(args.participant, args.timestep, args.checkpoint, 0.0)
    lo, hi = (np.array(s[:N_DRAW_WIRES]) for s in (pb.sim.layout.passive_lo, pb.sim.layout.passive_hi))
    b = pb.batch
    arrivals = {i: end_stop_arrivals(np.where(np.asarray(b.d_weight[i]) > 0, np.asarray(b.d_meas[i]), np.nan), lo, hi)
                for i in range(len(pb.trials))}
    print(f"machine: {describe()}; {len(pb.trials)} trials; step {cfg.timestep_s * 1e3:g} ms; at {args.checkpoint}")
    print("slider end-stop arrivals (measured draw wires, sample numbers): "
          + "; ".join(f"{pb.trials[i].trial_id} {a}" for i, a in arrivals.items() if a))
    report(pb, block, u, args, arrivals, "every sample weighted (end_stop_window_s = 0)")
    if args.mask_stops is not None:
        w = np.array(b.t_weight)
        for i, a in arrivals.items():
            for k in a:
                w[i, max(0, k - args.mask_stops):k + args.mask_stops + 1, :] = 0.0
        pb.batch = dataclasses.replace(b, t_weight=w)
        report(pb, block, u, args, arrivals, f"the torques zero-weighted within {args.mask_stops} samples of an arrival")
    return 0


if __name__ == "__main__":
    sys.exit(main())
