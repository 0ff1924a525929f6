"""``coexos-id`` command line: thin wrappers that parse arguments, call one library function, print.

Each group of verbs is one module of this package with ``register(subparsers)``, which adds its
parsers with ``set_defaults(run=...)``; the modules import their libraries lazily, inside the
verb, so ``coexos-id -h`` stays fast.
"""

from __future__ import annotations

import argparse
import re
import sys

from coexos_id.cli import basics, control, data, design, fit, sweep, view
from coexos_id.cli.errors import UserError

VERB_GROUPS = (
    basics,     # kinematics, params, simulate, demo
    data,       # validate, import-csv, simulate-cohort, plot
    fit,        # fit
    design,     # design (excitation design: a session file)
    sweep,      # sweep, plot-sweep
    control,    # control, sim-device
    view,       # view (MuJoCo's viewer on the native engine)
)


# Errors of user input that every command reports as one line and exit code 2.
def _user_error_types():
    from coexos_id.data.trialio import TrialFileError
    from coexos_id.fileio import NonFiniteError
    from coexos_id.model.build import ModelError
    from coexos_id.model.params import ParameterError
    return (UserError, ParameterError, TrialFileError, ModelError, NonFiniteError, FileExistsError,
            FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


def _version() -> str:
    from importlib import metadata
    try:
        return metadata.version("coexos-id")
    except metadata.PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error: ``coexos-id VERB: error: ...; see `coexos-id VERB -h```."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} -h`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="coexos-id", description="Co-Exos: identify, sweep and control a differentiable exoskeleton model.",
        epilog="`coexos-id COMMAND -h` describes a command and its options; README.md the workflows.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in VERB_GROUPS:
        group.register(sub)
    return parser


# A value that starts with '-' and a digit but is no plain number (``-50:0:25``, ``-1e3``) is taken by
# argparse for an option; glued to the option before it (``--phi=-50:0:25``) it is read as its value.
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)[\w.:+-]*$")


def _glue_negative_values(argv: list[str]) -> list[str]:
    out: list[str] = []
    for tok in argv:
        prev = out[-1] if out else ""
        if _NEGATIVE_VALUE.match(tok) and prev.startswith("--") and "=" not in prev and len(prev) > 2:
            out[-1] = f"{prev}={tok}"
        else:
            out.append(tok)
    return out


def main(argv: list[str] | None = None) -> int:
    from coexos_id import jaxsetup
    jaxsetup.quiet_startup()
    argv = _glue_negative_values(list(sys.argv[1:] if argv is None else argv))
    args = build_parser().parse_args(argv)     # -h, --version, a usage error (one line): SystemExit, as argparse's
    try:
        return int(args.run(args) or 0)
    except _user_error_types() as e:
        print(f"coexos-id {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"coexos-id {args.command}: interrupted", file=sys.stderr)
        return 130


def _one_line(e: BaseException) -> str:
    """The message of ``e``; an OSError as ``file: what`` (its own text names neither plainly)."""
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e)
