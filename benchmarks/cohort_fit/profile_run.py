"""Profile-likelihood intervals at a cohort fit's point, against the linear ones and the generator's truth.

Loads a cohort (``--cohort``, as ``run.py``), builds ``fit/default.toml``'s problem, starts at a checkpoint
(``--checkpoint``: a fit's point, mapped by label), optionally refits participants' blocks first with the
device held (``--polish P03``: where a fit had not converged in a block), then the Jacobian and the recipe's
covariance there, and the profile likelihood (``identify/profile.py``) of the parameters ``--profile``
names.  Prints and writes (``--json``) per parameter: estimate, linear and profile interval, truth, and
which interval holds it.

    .venv/bin/python benchmarks/cohort_fit/profile_run.py --cohort /tmp/c2020 \\
        --checkpoint benchmarks/cohort_fit/checkpoint_session20_seed2020_025.json \\
        --polish P03 --profile "P03/arm.*" --json /tmp/profile.json

``--at V1 V2 ...`` holds the one parameter ``--profile`` names at each value instead and prints the rise of
its block's cost after a refit (``profile.profile_point``): the profile's points, without the search.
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
    ap.add_argument("--checkpoint", type=Path, required=True, help="the fit's point (a checkpoint.json)")
    ap.add_argument("--timestep", type=float, default=None, help="the simulation step [s] (default: the recipe's)")
    ap.add_argument("--profile", nargs="+", required=True, help="patterns of the recipe's `profile` key")
    ap.add_argument("--profile-iterations", type=int, default=8)
    ap.add_argument("--polish", nargs="*", default=[], help="participants whose blocks are refitted first")
    ap.add_argument("--polish-iterations", type=int, default=20)
    ap.add_argument("--only", nargs="*", default=[], help="only these participants' trials")
    ap.add_argument("--at", nargs="+", type=float, default=None,
                    help="instead of the intervals: hold the (one) parameter --profile names at each of these "
                         "physical values, refit its block (--profile-iterations) and print the rise of the cost")
    ap.add_argument("--save-point", type=Path, default=None,
                    help="write the point after the polish here (a checkpoint: labels and u), before the profiles")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.cohort is not None:
        cohort_run.DATASET, cohort_run.TRUTH = args.cohort / "dataset", args.cohort / "truth.json"
    from coexos_id import jaxsetup
    cfg = dataclasses.replace(cohort_run.recipe(args.timestep), profile=tuple(args.profile),
                              profile_iterations=args.profile_iterations)
    jaxsetup.configure(x64=cfg.x64)
    import logging
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    from coexos_id.data import datasets
    from coexos_id.identify import optimize, problem, profile, run
    from machine_info import describe
    trials = problem.raw_trials_from_dataset(datasets.load(cohort_run.DATASET))
    if args.only:
        trials = [t for t in trials if t.participant in args.only]
    pb = problem.build_problem(trials, cfg)
    labels = pb.layout.labels()
    u, n = cohort_run.mapped_start(args.checkpoint, labels, pb.u0)
    print(f"machine: {describe()}; {len(trials)} trials of {cohort_run.DATASET}; step {cfg.timestep_s * 1e3:g} ms; "
          f"{n} of {u.size} unknowns from {args.checkpoint}", flush=True)
    t0 = time.perf_counter()
    doc = {"machine": describe(), "checkpoint": str(args.checkpoint), "timestep_s": cfg.timestep_s,
           "profile": args.profile, "polish": {}}
    options = dataclasses.replace(optimize.fit_options(cfg, args.polish_iterations), pattern_moves=0)

    def save(point):
        if args.save_point is not None:
            args.save_point.write_text(json.dumps({"labels": labels, "u": point.tolist(), "lambda": cfg.lambda0,
                                                   "history": [pb.cost(point)], "iteration": 0,
                                                   "timestep_s": cfg.timestep_s}))

    for pid in args.polish:
        block = profile.participant_block(pb.layout, pid)
        u, st = profile.refit_block(pb, u, block, options, label=f"{pid}'s block", on_step=save)
        doc["polish"][pid] = {"cost_history": st.history, "iterations": st.iterations, "stop": st.stop}
        print(f"{pid}'s block: {st.history[0]:.6g} -> {st.history[-1]:.6g} in {st.iterations} iterations "
              f"({st.stop})", flush=True)
    if args.at is not None:
        return points_at(pb, cfg, u, args, doc, t0)
    r, J, r_t = pb.evaluate(u, "recipe")
    state = optimize.OptimizerState(u, r, J, r_t, cfg.lambda0, [0.5 * float(r @ r)])
    cov, info = run.covariance(pb, cfg, state, J, 0, None)
    print(f"cost {0.5 * float(r @ r):.6g}; Jacobian and covariance after {time.perf_counter() - t0:.0f} s", flush=True)
    profiled, record = profile.profile_intervals(pb, cfg, u, r, J, cov)
    truth = cohort_run.truth_by_label(labels)
    rows = []
    for lab, rec in record.items():
        t = truth.get(lab)
        inside = lambda iv, t=t: None if t is None else bool(iv[0] <= t <= iv[1])
        rows.append({"label": lab, "truth": t, **rec, "covered_linear": inside(rec["linear"]),
                     "covered_profile": inside(rec["profile"])})
    doc.update(rows=rows, elapsed_s=time.perf_counter() - t0, cost=0.5 * float(r @ r))
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1, allow_nan=False, default=float))
    mark = lambda c: "-" if c is None else ("in" if c else "MISS")
    print(f"{'parameter':40s} {'estimate':>9s} {'linear 95 %':>21s} {'profile 95 %':>21s} {'truth':>9s} linear/profile")
    for row in rows:
        lin, pro = row["linear"], row["profile"]
        truth_txt = "-" if row["truth"] is None else f"{row['truth']:.4g}"
        print(f"{row['label']:40s} {row['estimate']:9.4g} [{lin[0]:9.4g}, {lin[1]:9.4g}] [{pro[0]:9.4g}, {pro[1]:9.4g}]"
              f"{' open' if any(row['open']) else ''} {truth_txt:>9s} {mark(row['covered_linear'])}/"
              f"{mark(row['covered_profile'])}"
              + (f"  lower cost found: {row['lower_cost_found']:.3g}" if "lower_cost_found" in row else ""))
    known = [row for row in rows if row["truth"] is not None]
    print(f"covered: linear {sum(row['covered_linear'] for row in known)} / {len(known)}, "
          f"profile {sum(row['covered_profile'] for row in known)} / {len(known)}; {time.perf_counter() - t0:.0f} s")
    return 0


def points_at(pb, cfg, u, args, doc, t0) -> int:
    """``--at``: the profile's points at chosen values of one parameter (``profile.profile_point``)."""
    from coexos_id.identify import optimize, profile
    from coexos_id.identify.residuals import to_physical
    named = profile.selected(cfg.profile, pb.layout)
    labels = pb.layout.labels()
    if len(named) != 1:
        raise SystemExit(f"--at takes one parameter; --profile names {len(named)}: "
                         + ", ".join(labels[j] for j in named))
    g = named[0]
    block = profile.block_of(pb.layout, g)
    r, J = pb.evaluate_block(u, block.trials, block.free, True)
    options = dataclasses.replace(optimize.fit_options(cfg, cfg.profile_iterations), pattern_moves=0)
    doc["points"] = []
    print(f"{labels[g]} at {float(to_physical(u[g:g + 1], pb.lo[g:g + 1], pb.hi[g:g + 1])[0]):.6g}: block cost "
          f"{0.5 * float(r @ r):.6g} ({time.perf_counter() - t0:.0f} s)", flush=True)
    for value in args.at:
        rise, end, how = profile.profile_point(pb, u, g, value, options, J.T @ J)
        x = None if end is None else np.asarray(to_physical(end, pb.lo, pb.hi))
        same = [j for j in block.free if labels[j].split("/")[0] == labels[g].split("/")[0] and "/arm." in labels[j]]
        doc["points"].append({"value": value, "rise": rise if np.isfinite(rise) else None, "how": how,
                              "arm": {} if x is None else {labels[j]: float(x[j]) for j in same}})
        print(f"  held at {value:.6g}: the block's cost rises {rise:.4g}, {how}; {time.perf_counter() - t0:.0f} s; "
              + ", ".join(f"{labels[j].split('/')[-1]} {x[j]:.4g}" for j in same if x is not None), flush=True)
        if args.json:
            args.json.write_text(json.dumps(doc, indent=1, allow_nan=False, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
