"""The options that name one of the paper's trials, shared by the verbs that simulate one (simulate, view)."""

from __future__ import annotations

from pathlib import Path


def add_trial_arguments(p) -> None:
    """``--experiment --plane --elbow --released --speed --params --side`` on the parser ``p``."""
    p.add_argument("--experiment", default="I", metavar="I..IV", help="the paper's experiment (default I)")
    p.add_argument("--plane", type=float, default=None, metavar="DEG", help="elevation plane (default 90)")
    p.add_argument("--elbow", type=float, default=None, metavar="DEG", help="elbow angle alpha (180 = extended)")
    p.add_argument("--released", action="store_true", help="Experiment IV with the passive joints released")
    p.add_argument("--speed", type=float, default=15.0, metavar="DEG_S", help="mean elevation speed (15)")
    p.add_argument("--params", type=Path, default=None, metavar="FILE.json", help="parameter file (defaults)")
    p.add_argument("--side", choices=("right", "left"), default="right")


def trial_from_args(args):
    """The trial and the parameters the options name -> ``(protocol.TrialSpec, Params)``; UserError if wrong."""
    from coexos_id.cli.errors import UserError
    from coexos_id.experiments import protocol
    from coexos_id.model import paramfile, params
    if args.experiment not in protocol.EXPERIMENTS:
        raise UserError(f"unknown experiment {args.experiment!r}: choose one of {', '.join(protocol.EXPERIMENTS)}")
    if args.released and args.experiment != "IV":
        raise UserError("--released applies to Experiment IV only")
    p = paramfile.load(args.params) if args.params else params.default_params()
    try:
        spec = protocol.experiment(args.experiment, args.plane, args.elbow,
                                   released=True if args.released else None, speed_deg_s=args.speed)
    except ValueError as e:
        raise UserError(str(e)) from None
    return spec, p
