"""``coexos-id fit``: identify the model from a dataset (cohort, or a new patient with --prior)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from coexos_id.cli import argtypes


def register(sub) -> None:
    p = sub.add_parser("fit", help="identify springs, friction, tissue hysteresis from a dataset",
                       description="Fit the recipe's device and participant parameters to a dataset's trials "
                                   "(fit/README.md): writes DIR/params.json with 95 % intervals, the sensor "
                                   "errors and a chi-square check, one parameter file per participant, the "
                                   "fitted MJCF and an HTML report.")
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset directory (manifest.json + trials)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="results folder: params.json, participants/, report/, the MJCF and manifest.json (what the "
                        "fit wrote); a new or empty folder, or an earlier fit's (required unless --check)")
    p.add_argument("--config", type=Path, default=None, metavar="FIT.toml", help="fit recipe (fit/*.toml)")
    p.add_argument("--prior", type=Path, default=None, metavar="PARAMS.json",
                   help="a cohort fit: fix its device parameters, fit only the participant (new patient)")
    p.add_argument("--participant", action="append", default=None, metavar="ID",
                   help="fit only these participants' trials (repeatable)")
    p.add_argument("--max-iterations", type=argtypes.number("iterations", lo=0, hi=10**6, integer=True), default=None,
                   metavar="N",
                   help="cap on the optimiser's iterations (default: the recipe's max_iterations)")
    p.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.json")
    p.add_argument("--check", action="store_true",
                   help="read the dataset, recipe and prior and set the problem up, say what would be fitted, "
                        "and stop: nothing is simulated or written")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier fit's results in DIR (only the files its manifest lists are replaced or "
                        "removed; nothing else in DIR is touched)")
    p.set_defaults(run=run_fit)


def run_fit(args) -> int:
    import dataclasses

    from coexos_id import jaxsetup
    from coexos_id.cli.errors import UserError
    from coexos_id.identify.config import FitConfig, FitError
    try:
        cfg = FitConfig.load(args.config) if args.config else FitConfig()
    except FitError as e:
        raise UserError(str(e)) from None
    if args.max_iterations is not None:
        cfg = dataclasses.replace(cfg, max_iterations=args.max_iterations)
    if args.out is None and not args.check:
        raise UserError("--out DIR is required (the results folder), unless --check")
    jaxsetup.configure(x64=cfg.x64)
    from coexos_id.data import datasets
    from coexos_id.identify import problem, results
    from coexos_id.identify.run import run_fit
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:                                   # before anything runs: a folder that is not the fit's is refused
        if args.out is not None:
            results.check_out_dir(args.out, overwrite=args.overwrite, resume=args.resume)
    except FitError as e:
        raise UserError(str(e)) from None
    if args.resume and args.out is not None:
        _check_checkpoint(args.out / "checkpoint.json")
    ds = datasets.load(args.dataset)
    trials = problem.raw_trials_from_dataset(ds)
    if args.participant:
        known = {t.participant for t in trials}
        missing = sorted(set(args.participant) - known)
        if missing:
            raise UserError(f"{args.dataset}: no trials for participant(s) {missing}; the dataset has {sorted(known)}")
        trials = [t for t in trials if t.participant in args.participant]
    prior, prior_std = None, None
    try:
        if args.prior:
            prior, prior_std = results.load_prior(args.prior)
        if args.check:
            return _check_only(trials, cfg, prior, prior_std)
        result = run_fit(trials, cfg, prior=prior, prior_std=prior_std, participant_only=prior is not None,
                         checkpoint=args.out / "checkpoint.json", resume=args.resume)
    except FitError as e:
        raise UserError(str(e)) from None
    inputs = {"dataset": args.dataset.resolve(), "recipe": args.config.resolve() if args.config else
              "built-in defaults (no --config)", "prior": args.prior.resolve() if args.prior else None,
              "participants": ", ".join(args.participant) if args.participant else None,
              "max_iterations": args.max_iterations, "resumed": "yes" if args.resume else None}
    paths = results.write_results(result, cfg, args.out, overwrite=True, inputs=inputs)
    print(f"fit: {len(trials)} trial(s), {result.layout.size} parameters, {result.iterations} iteration(s), "
          f"{'converged' if result.converged else 'iteration limit reached'} in {result.wall_time_s:.0f} s")
    print("residual RMS: " + ", ".join(f"{k} {v:.3g}" for k, v in result.residual_rms.items()))
    for w in result.identifiability:
        print("weakly identified: " + " + ".join(f"{v:+.2f} {n}" for n, v in w["combination"]))
    for what, path in paths.items():
        print(f"{what}: {path}")
    return 0


def _check_only(trials, cfg, prior, prior_std) -> int:
    """``--check``: the problem set up as the fit would (every recipe and data check), then a summary."""
    from coexos_id.identify import problem
    pb = problem.build_problem(trials, cfg, prior=prior, prior_std=prior_std, participant_only=prior is not None)
    lay = pb.layout
    print(f"fit --check: {len(trials)} trial(s) of {len(lay.participants)} participant(s); {lay.size} unknowns "
          f"({len(lay.device_names)} device, {len(lay.participant_names)} per participant, the rest per trial); "
          f"engine {pb.engine}, Jacobian {pb.jacobian_mode}, step {cfg.timestep_s * 1e3:g} ms; the drives follow "
          f"{'their logged reference' if cfg.drive_reference == 'logged' else 'the measured angles'}"
          f"{' with the feed-forward' if cfg.feedforward else ''}; nothing was run")
    for name in lay.device_names + lay.participant_names:
        print(f"  {name}")
    return 0


def _check_checkpoint(path: Path) -> None:
    """``--resume``: a checkpoint that is there must be one (``run.start_or_resume`` reads it as it is)."""
    import json

    from coexos_id.cli.errors import UserError
    if not path.exists():
        return
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: not a readable fit checkpoint ({e}); delete it to start again, or drop --resume") \
            from None
    missing = sorted({"labels", "u", "lambda", "history", "iteration"} - set(doc if isinstance(doc, dict) else ()))
    if missing:
        raise UserError(f"{path}: not a fit checkpoint (no {', '.join(missing)}); delete it to start again, or "
                        f"drop --resume")
