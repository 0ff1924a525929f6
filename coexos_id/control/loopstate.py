"""What the control loop (``loop.ControlLoop``) carries from cycle to cycle, and one cycle's record."""

from __future__ import annotations

import dataclasses

import numpy as np

from coexos_id.control.runlog import Phase

_ZEROS5 = np.zeros(5)


@dataclasses.dataclass
class LoopState:
    """What one session's loop carries from cycle to cycle."""
    n_run: int                           # cycles of the RUN phase
    max_cycles: int                      # a fault held this long ends the session even without stop_on_fault
    t0: float                            # start of the real-time grid (moves on when whole periods are lost)
    rest_tau: np.ndarray                 # (rest_cycles, 5) torque sensors of the rest check (ring buffer)
    rest_w: np.ndarray                   # (rest_cycles, 5) velocities of the rest check
    cw: np.ndarray                       # (5,) controlwords of the cycle
    k: int = 0
    phase: Phase = Phase.REST
    phase_k: int = 0                     # cycle the REST or ENABLE phase began
    rest_k: int = 0                      # rest-check samples taken
    enabled_cycle: int | None = None
    task0: int = 0                       # cycle the task began (RUN)
    fault_k: int | None = None
    stop_k: int | None = None
    reset_edge: bool = False             # send the fault-reset edge in this REST cycle
    grace_k: int = -10**9                # cycle of the last reset: status checks wait grace_cycles after it
    rest_terms: object = None            # the rest phase's latest model warm-up (compensation.Terms)
    qs_k: np.ndarray = dataclasses.field(default_factory=lambda: np.full(5, -1))   # cycle QUICK STOP ACTIVE was first seen


@dataclasses.dataclass
class Cycle:
    """One cycle's feedback (SI) and what the phase's rule made of it."""
    tick: float
    late: float
    fresh: bool
    t_fb: float                          # feedback complete (compute time counts from here)
    now: float                           # the watchdogs' clock
    statusword: np.ndarray
    q: np.ndarray
    w: np.ndarray
    tau_s: np.ndarray                    # torque sensors [N*m]
    d_m: np.ndarray | None               # draw-wire lengths [m], if fresh
    states: list
    gain: float = 0.0
    tau: np.ndarray = dataclasses.field(default_factory=lambda: _ZEROS5)
    ref: np.ndarray = dataclasses.field(default_factory=lambda: np.full(5, np.nan))
    out: np.ndarray | None = None
    t_end: float = 0.0
    warm: bool = False                   # the rest phase's model warm-up is due after the RPDOs
    law_called: bool = False             # the law ran: its model refresh (if due) after the RPDOs
