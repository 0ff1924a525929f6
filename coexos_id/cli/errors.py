"""The one exception type of the command line: an error in what the user asked for."""

from __future__ import annotations


class UserError(Exception):
    """An error in what the user asked for; printed as one line without a traceback (exit code 2)."""
