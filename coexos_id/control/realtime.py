"""Process settings of a real-time session: GIL hand-over, the garbage collector, the scheduler.

The controller and the simulated device are Python threads sharing a GIL per process; on a shared
two-core machine three things decide whether a 2 ms cycle keeps its deadline:

* :data:`SWITCH_INTERVAL_S`: Python hands the GIL to a waiting thread only every
  ``sys.getswitchinterval()`` (5 ms by default), far too long for a cycle whose receive thread
  must run as soon as the TPDOs arrive;
* :func:`freeze_heap`: a full collection with JAX and the model loaded walks ~170k objects
  (~80 ms on the 2-core VM) with the GIL held -- longer than the heartbeat timeout (35 ms);
* :func:`set_fifo_priority`: other processes' threads at the same priority delay a waking
  control thread by up to a scheduler time slice (measured: wake-up lateness p50 0.1-1 ms with two
  other busy processes); ``SCHED_FIFO`` runs it first.  Opt-in (``control --rt-priority``): it
  needs ``CAP_SYS_NICE`` and takes precedence over everything else on the machine.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
import threading

SWITCH_INTERVAL_S = 2e-4
MAX_PRIORITY = 99


def configure_threads() -> None:
    """The GIL's switch interval for a real-time process (:data:`SWITCH_INTERVAL_S`)."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)


def freeze_heap() -> None:
    """Collect once, then move every object into the collector's permanent generation
    (``gc.freeze``): later collections -- the loop's before its cycles, the simulated device's
    whenever allocations trigger one -- skip them.  ``gc.unfreeze`` undoes it."""
    gc.collect()
    gc.freeze()


@contextlib.contextmanager
def quiet_heap():
    """For a session: :func:`freeze_heap`, then the collector off until the end (no automatic
    collection either -- a generation-2 one would pause the master's heartbeat sender and the
    receive thread), then unfrozen and re-enabled if it was.  Enter it before the heartbeat starts."""
    was_enabled = gc.isenabled()
    freeze_heap()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def check_fifo_priority(priority: int) -> None:
    """Raise as :func:`set_fifo_priority` would, without changing this thread (a helper thread
    tries it): for refusing a session before anything starts."""
    errors: list[BaseException] = []

    def probe():
        try:
            set_fifo_priority(priority)
        except (PermissionError, ValueError) as e:
            errors.append(e)
    t = threading.Thread(target=probe, name="rt-priority-probe")
    t.start()
    t.join()
    if errors:
        raise errors[0]


def normal_priority() -> None:
    """Back to normal scheduling (``SCHED_OTHER``) for the calling thread; no-op where unsupported."""
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def set_fifo_priority(priority: int) -> None:
    """Real-time scheduling (``SCHED_FIFO`` at ``priority``, 1-99) for the calling thread and the
    threads it starts from now on.  Raises ``PermissionError`` with what to do when not allowed."""
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"real-time priority must be 1-{MAX_PRIORITY}, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        raise PermissionError("real-time scheduling needs Linux (os.sched_setscheduler)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise PermissionError(f"SCHED_FIFO priority {priority} is not allowed for this user: run as root, "
                              "grant CAP_SYS_NICE (setcap cap_sys_nice+ep on the Python binary) or raise "
                              "RLIMIT_RTPRIO (ulimit -r); or leave out --rt-priority") from None
