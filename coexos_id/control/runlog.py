"""The control log: its columns, one row per cycle, the writer thread that collects the rows, and
the session's result that holds them (what ``session`` writes to ``control_log.parquet``).

Columns: ``LOG_SCALARS``, then per joint R1-R5 each quantity of ``LOG_PER_JOINT``
(``q_R1_rad`` ... ``misalignment_R5_nm``); a row is built by name with :func:`log_row`.
"""

from __future__ import annotations

import dataclasses
import enum
import queue
import threading

import numpy as np

from coexos_id.model import names


class Phase(enum.IntEnum):
    REST = 0        # brakes on, drives SWITCHED ON: torque sensors vs model
    ENABLE = 1      # walking the CiA 402 state machine to OPERATION ENABLED
    RUN = 2         # the mode's control law, soft start
    STOP = 3        # controlled stop: disable operation (brakes), then disable voltage
    FAULT = 4       # quick stop, zero torque, latched
    DONE = 5


LOG_SCALARS = ("cycle", "t_s", "wall_s", "late_s", "compute_s", "end_s", "phase", "gain", "faulted", "fresh")
# per-joint quantities of the log: (name, unit suffix) -> columns f"{name}_{joint}{suffix}", R1-R5
LOG_PER_JOINT = (("q", "_rad"), ("w", "_rad_s"), ("sensor", "_nm"), ("cmd", "_nm"), ("out", "_nm"),
                 ("controlword", ""), ("statusword", ""), ("ref", "_rad"), ("gravity", "_nm"), ("support", "_nm"),
                 ("friction", "_nm"), ("misalignment", "_nm"))
LOG_COLUMNS = list(LOG_SCALARS) + [f"{q}_{j}{unit}" for q, unit in LOG_PER_JOINT for j in names.ACTIVE_JOINTS]
_COL = {c: i for i, c in enumerate(LOG_COLUMNS)}
# where each per-joint quantity's five columns are, found by their names
_JOINT_COLS = {q: np.array([_COL[f"{q}_{j}{unit}"] for j in names.ACTIVE_JOINTS]) for q, unit in LOG_PER_JOINT}


def log_row(values: dict) -> np.ndarray:
    """One row of the control log from ``{name: value}``: a scalar column's name (``"t_s"``) or a
    per-joint quantity's (``"q"``: its five values, R1-R5).  Columns not given are NaN."""
    row = np.full(len(LOG_COLUMNS), np.nan)
    for name, value in values.items():
        if name in _JOINT_COLS:
            row[_JOINT_COLS[name]] = value
        else:
            row[_COL[name]] = value
    return row


def column_index(name: str) -> int:
    """Index of the column ``name`` in a log row."""
    return _COL[name]


class LogWriter:
    """Collects the loop's rows from a queue in its own thread (the loop only enqueues)."""

    def __init__(self, maxsize: int = 100_000):
        self.queue: queue.Queue = queue.Queue(maxsize)
        self.dropped = 0
        self._chunks: list[np.ndarray] = []
        self._thread = threading.Thread(target=self._run, name="control-log", daemon=True)
        self._thread.start()

    def put(self, row: np.ndarray) -> None:
        try:
            self.queue.put_nowait(row)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        rows = []
        while True:
            row = self.queue.get()
            if row is None:
                break
            rows.append(row)
            if len(rows) >= 1000:
                self._chunks.append(np.stack(rows))
                rows = []
        if rows:
            self._chunks.append(np.stack(rows))

    def close(self) -> np.ndarray:
        self.queue.put(None)
        self._thread.join()
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, len(LOG_COLUMNS)))


@dataclasses.dataclass
class RunResult:
    log: np.ndarray                      # (cycles, len(LOG_COLUMNS))
    events: list
    enabled_cycle: int | None
    run_cycles: int
    period_s: float
    dropped_log_rows: int
    refused: str | None                  # why the session never ran, if it did not
    skipped_ticks: int = 0               # whole periods lost to a late cycle (the grid restarts after them)
    realtime: bool = True                # False: lock-step simulation, no wall-clock deadlines

    def column(self, name: str) -> np.ndarray:
        return self.log[:, _COL[name]]

    def columns(self, prefix: str, suffix: str = "") -> np.ndarray:
        return np.stack([self.column(f"{prefix}_{j}{suffix}") for j in names.ACTIVE_JOINTS], axis=1)

    def timing(self) -> dict[str, float]:
        """Compute time per cycle (feedback in -> RPDO out), wake-up lateness, and deadline misses
        (RPDOs sent after the next cycle's SYNC was due) of the RUN phase."""
        run = self.column("phase") == Phase.RUN
        c = self.column("compute_s")[run]
        late = self.column("late_s")[run]
        if not len(c):
            return {"cycles": 0}
        if not self.realtime:
            return {"cycles": int(run.sum()), "lockstep": True, "compute_p50_us": float(np.percentile(c, 50) * 1e6),
                    "compute_p99_us": float(np.percentile(c, 99) * 1e6),
                    "stale_cycles": int((self.column("fresh")[run] < 0.5).sum())}
        cycle_end = self.column("end_s")[run]
        return {"cycles": int(run.sum()), "compute_p50_us": float(np.percentile(c, 50) * 1e6),
                "compute_p99_us": float(np.percentile(c, 99) * 1e6), "compute_max_us": float(c.max() * 1e6),
                "wake_late_p50_us": float(np.percentile(late, 50) * 1e6),
                "wake_late_p99_us": float(np.percentile(late, 99) * 1e6),
                "deadline_misses": int((cycle_end > self.period_s).sum()), "skipped_ticks": self.skipped_ticks,
                "cycle_end_p99_us": float(np.percentile(cycle_end, 99) * 1e6),
                "stale_cycles": int((self.column("fresh")[run] < 0.5).sum())}
