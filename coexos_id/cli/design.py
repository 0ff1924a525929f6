"""``coexos-id design``: the shortest session that identifies a patient (excitation design)."""

from __future__ import annotations

import sys
from pathlib import Path

from coexos_id.cli import argtypes

DEFAULT_RECIPE = Path(__file__).resolve().parents[2] / "fit" / "new_patient.toml"


def register(sub) -> None:
    p = sub.add_parser("design", help="design a session that identifies a new patient within a time budget",
                       description="Choose trials of the exoskeleton's own movements (elevation cycles, small "
                                   "reversals, rotations, plane, elbow and pronation moves under the paper's four "
                                   "conditions) that minimise the predicted covariance of the recipe's patient "
                                   "parameters, expected over draws from the prior, within the budget; every trial "
                                   "passes the controller's task check of the device profile.  Writes the session "
                                   "file (simulate --session, control --session read it) and a report beside it.")
    p.add_argument("--prior", required=True, metavar="PARAMS.json",
                   help="a cohort fit's params.json (its 'cohort' spreads are the prior), or 'population' for the "
                        "synthetic population's spread around the defaults")
    p.add_argument("--budget-s", type=argtypes.number("trial time, s", lo=5.0, hi=1800.0), default=60.0,
                   metavar="S", help="total trial time of the session [s] (default: %(default)s)")
    p.add_argument("--out", type=Path, required=True, metavar="SESSION.toml", help="the session file to write")
    p.add_argument("--objective", choices=("D", "A", "E"), default="A",
                   help="D: log det of the covariance; A: mean relative variance; E: worst combination "
                        "(default: %(default)s)")
    p.add_argument("--config", type=Path, default=DEFAULT_RECIPE, metavar="FIT.toml",
                   help="the fit recipe whose participant parameters are designed for (default: fit/new_patient.toml)")
    p.add_argument("--profile", type=Path, default=None, metavar="PROFILE.toml",
                   help="device profile whose limits every trial must pass (default: controller/coexos.toml)")
    p.add_argument("--draws", type=argtypes.number("draws", lo=1, hi=50, integer=True), default=3, metavar="N",
                   help="parameter sets the criterion is averaged over: the prior's mean and N-1 draws (default: "
                        "%(default)s)")
    p.add_argument("--blocks", default=None, metavar="KIND,...",
                   help="only these building blocks (cycle, rotation, plane, elbow, pronation, wiggle, twist: "
                        "design/candidates.py; default: all)")
    p.add_argument("--conditions", default=None, metavar="C,...",
                   help="only these conditions of the paper (I: upper arm, P1/P2 locked; II: upper arm, released; "
                        "III: both cuffs, released; IV: both cuffs, locked; default: all)")
    p.add_argument("--seed", type=argtypes.number("seed", lo=0, hi=2**32 - 1, integer=True), default=0,
                   help="seed of the draws from the prior (default: %(default)s)")
    p.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="report folder (default: SESSION_design/ beside the session file)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing session file and report")
    p.set_defaults(run=run_design)


def _names_in(text: str | None, allowed: tuple[str, ...], option: str) -> tuple[str, ...]:
    """A comma-separated list of names from ``allowed`` (all of them for None)."""
    from coexos_id.cli.errors import UserError
    if text is None:
        return allowed
    got = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in got if x not in allowed]
    if bad or not got:
        raise UserError(f"{option} {text!r}: give names from {', '.join(allowed)}, comma-separated")
    return got


def run_design(args) -> int:
    from coexos_id import jaxsetup
    from coexos_id.cli.errors import UserError
    from coexos_id.identify.config import FitConfig, FitError
    report_dir = args.report or args.out.with_name(args.out.stem + "_design")
    for path in (args.out, report_dir):
        if path.exists() and not args.overwrite:
            raise UserError(f"{path} exists; pass --overwrite to replace it")
    if args.out.suffix != ".toml":
        raise UserError(f"--out {args.out}: a session file ends in .toml")
    try:
        cfg = FitConfig.load(args.config)
    except FitError as e:
        raise UserError(str(e)) from None
    jaxsetup.configure(x64=cfg.x64)
    from coexos_id.control.profile import DEFAULT_PROFILE, ProfileError, load_profile
    from coexos_id.design import candidates
    from coexos_id.design import prior as dprior
    from coexos_id.design import report
    from coexos_id.design.run import DesignError, design_session
    from coexos_id.experiments import session_plan
    from coexos_id.identify import results
    from coexos_id.identify.config import PARTICIPANT_PREFIXES, select_names
    try:
        profile = load_profile(args.profile or DEFAULT_PROFILE)
        if args.prior == "population":
            prior, prior_std = dprior.population_prior(select_names(cfg.participant, PARTICIPANT_PREFIXES,
                                                                    "participant"))
        else:
            prior, prior_std = results.load_prior(args.prior)
        library = candidates.library(conditions=_names_in(args.conditions, tuple(candidates.CONDITIONS),
                                                          "--conditions"),
                                     kinds=_names_in(args.blocks, candidates.KINDS, "--blocks"))
        d = design_session(prior, prior_std, cfg, budget_s=args.budget_s, objective=args.objective,
                           draws=args.draws, seed=args.seed, profile=profile, library=library,
                           progress=lambda line: print(f"design: {line}", file=sys.stderr, flush=True))
    except (FitError, DesignError, ProfileError) as e:
        raise UserError(str(e)) from None
    session = session_plan.Session(d.session.trials, d.session.name, d.session.description,
                                   {"objective": d.objective, "budget_s": args.budget_s, "draws": d.draws,
                                    "prior": str(args.prior), "recipe": str(args.config)})
    session_plan.write_session(args.out, session)
    paths = report.write_report(d, report_dir)
    wd, wp = d.designed.relative_width95, d.protocol.relative_width95
    print(f"design: {len(session.trials)} trials, {session.duration_s:.1f} s of {args.budget_s:g} s, "
          f"{d.candidates} candidates, {len(d.refused)} refused by the task check, {d.wall_time_s:.0f} s")
    print(f"predicted 95 % width / value: worst {wd.max():.3f} (paper's protocol {wp.max():.3f}), "
          f"mean {wd.mean():.3f} ({wp.mean():.3f})")
    for t in session.trials:
        print(f"  {t.id}: {t.duration_s:.1f} s")
    print(f"session: {args.out}")
    for what, path in paths.items():
        print(f"{what}: {path}")
    return 0
