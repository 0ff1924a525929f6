"""Argument types of the command line: finite numbers within stated bounds, checked by argparse.

A bad value ends as argparse's one-line usage error naming the option (exit code 2), e.g.
``argument --plane: 500 is outside -30..135 (plane of elevation, deg)``.
"""

from __future__ import annotations

import argparse
import math


def number(what: str = "", *, lo: float | None = None, hi: float | None = None, gt: float | None = None,
           integer: bool = False):
    """An argparse ``type``: a finite float (an int if ``integer``) with ``lo <= x <= hi`` and ``x > gt``."""
    def parse(text: str):
        try:
            x = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if integer else 'a number'}, got {text!r}") from None
        about = f" ({what})" if what else ""
        if not math.isfinite(x):
            raise argparse.ArgumentTypeError(f"{text} is not a finite number{about}")
        if lo is not None and hi is not None and not lo <= x <= hi:
            raise argparse.ArgumentTypeError(f"{text} is outside {lo:g}..{hi:g}{about}")
        if lo is not None and x < lo:
            raise argparse.ArgumentTypeError(f"{text}: must be >= {lo:g}{about}")
        if hi is not None and x > hi:
            raise argparse.ArgumentTypeError(f"{text}: must be <= {hi:g}{about}")
        if gt is not None and not x > gt:
            raise argparse.ArgumentTypeError(f"{text}: must be > {gt:g}{about}")
        return x
    parse.__name__ = "integer" if integer else "number"       # argparse names the type in its messages
    return parse
