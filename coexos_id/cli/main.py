"""``coexos-id`` command line: thin wrappers that parse arguments, call one library function, print.

Each group of verbs is one module of this package with ``register(subparsers)``, which adds its
parsers with ``set_defaults(run=...)``; the modules import their libraries lazily, inside the
verb, so ``coexos-id -h`` stays fast.
"""

from __future__ import annotations

import argparse
import sys

from coexos_id.cli import basics, control, data, fit, sweep, view
from coexos_id.cli.errors import UserError

VERB_GROUPS = (
    basics,     # kinematics, params, simulate, demo
    data,       # validate, import-csv, simulate-cohort, plot
    fit,        # fit
    sweep,      # sweep, plot-sweep
    control,    # control, sim-device
    view,       # view (MuJoCo's viewer on the native engine)
)


# Errors of user input that every command reports as one line and exit code 2.
def _user_error_types():
    from coexos_id.data.trialio import TrialFileError
    from coexos_id.model.build import ModelError
    from coexos_id.model.params import ParameterError
    return (UserError, ParameterError, TrialFileError, ModelError, FileExistsError, FileNotFoundError)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="coexos-id", description="Co-Exos: identify, sweep and control a differentiable exoskeleton model.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in VERB_GROUPS:
        group.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except _user_error_types() as e:
        print(f"coexos-id {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"coexos-id {args.command}: interrupted", file=sys.stderr)
        return 130
