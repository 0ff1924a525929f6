"""The options that name one of the paper's trials, shared by the verbs that simulate one (simulate, view)."""

from __future__ import annotations

from pathlib import Path


def add_trial_arguments(p) -> None:
    """``--experiment --plane --elbow --released --speed --params --side`` on the parser ``p``."""
    from coexos_id.cli.argtypes import number
    from coexos_id.data.manifest import ELBOW_RANGE_DEG, PLANE_RANGE_DEG
    p.add_argument("--experiment", default="I", metavar="I..IV", help="the paper's experiment (default I)")
    p.add_argument("--plane", type=number("plane of elevation, deg", lo=PLANE_RANGE_DEG[0], hi=PLANE_RANGE_DEG[1]),
                   default=None, metavar="DEG", help=f"elevation plane, {PLANE_RANGE_DEG[0]:g}..{PLANE_RANGE_DEG[1]:g} "
                                                     f"(default: the experiment's, 90)")
    p.add_argument("--elbow", type=number("elbow angle, deg", lo=ELBOW_RANGE_DEG[0], hi=ELBOW_RANGE_DEG[1]),
                   default=None, metavar="DEG", help="elbow angle alpha, 30..180, 180 = extended "
                                                     "(default: the experiment's)")
    p.add_argument("--released", action="store_true", help="Experiment IV with the passive joints released")
    p.add_argument("--speed", type=number("deg/s", gt=0, hi=1000), default=15.0, metavar="DEG_S",
                   help="mean elevation speed [deg/s] (default %(default)g)")
    p.add_argument("--params", type=Path, default=None, metavar="FILE.json", help="parameter file (default: "
                                                                                  "the defaults)")
    p.add_argument("--side", choices=("right", "left"), default="right", help="arm side (default %(default)s)")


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
