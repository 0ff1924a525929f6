"""What is wrong with a dataset: one :class:`DatasetProblem` per problem, with its file, column and rows.

Rows are counted from 0 (the first data row of the Parquet file is row 0).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from coexos_id.data import trialio


@dataclasses.dataclass(frozen=True)
class DatasetProblem:
    """One problem: the file, the field or column, the rows (0-based) and what is wrong."""
    file: str
    message: str
    column: str | None = None
    rows: tuple[int, ...] = ()
    n_rows: int = 0               # rows affected in all (``rows`` holds the first few)

    def __str__(self) -> str:
        where = [self.file]
        if self.column:
            where.append(self.column if self.file.endswith(".json") else f"column {self.column}")
        if self.rows:
            where.append(_rows_text(self.rows, self.n_rows))
        return ": ".join([", ".join(where), self.message])


class DatasetError(trialio.TrialFileError):
    """A dataset that cannot be used; ``problems`` lists every problem found."""

    def __init__(self, problems: list[DatasetProblem], root: Path | None = None):
        self.problems = list(problems)
        head = f"{root}: " if root else ""
        shown = "\n  ".join(str(p) for p in self.problems[:20])
        more = f"\n  ... and {len(self.problems) - 20} more" if len(self.problems) > 20 else ""
        super().__init__(f"{head}{len(self.problems)} problem(s); run `coexos-id validate` for the full list:"
                         f"\n  {shown}{more}")


def _rows_text(rows: tuple[int, ...], n: int) -> str:
    runs, start = [], rows[0]
    for a, b in zip(rows, rows[1:] + (None,)):
        if b != a + 1:
            runs.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    more = n - len(rows)
    return ("row " if n == 1 else "rows ") + ", ".join(runs) + (f" (+{more} more)" if more > 0 else "")


def rows_problem(file: str, column: str, mask: np.ndarray, message: str, limit: int = 8) -> DatasetProblem:
    """A problem of the rows where ``mask`` is true (the first ``limit`` listed, all counted)."""
    idx = np.flatnonzero(mask)
    return DatasetProblem(file, message, column, tuple(int(i) for i in idx[:limit]), int(idx.size))
