"""The master's cycle: which SYNC the bus is in, the TPDOs still missing, and who sends SYNC.

Two sources of SYNC (``[bus] sync_source`` of the profile, :data:`SYNC_SOURCES`):

``loop``
    The control loop sends each SYNC itself at its tick (``Master.sync`` -> :meth:`CycleClock.begin`
    with the loop's cycle): the loop owns the cycle.  The default, and what the lock-step
    simulation needs (the simulated device steps on SYNC; a timer on the wall clock would not wait
    for a slow lock-step cycle).
``periodic``
    The interface's cyclic task sends SYNC (``canopen.SyncProducer.start`` -> python-can
    ``send_periodic``: the SocketCAN broadcast manager on socketcan, timed by the kernel; python-can's
    sender thread on an interface without one), started before cycle 0 and stopped after the last:
    no Python pause of the session delays a SYNC.  The loop waits for each SYNC as it is seen on the
    bus (:meth:`CycleClock.wait_sync`), then for the TPDOs that follow it.  Where the master sees it:
    the kernel loops a broadcast-manager frame back to the master's raw socket (a received frame);
    python-can's sender thread reports it through ``LoggingBus.on_sync`` just before it sends it (so
    no TPDO can beat it).  Each SYNC seen starts the next cycle (0, 1, 2, ...); a loop that finds a
    later SYNC than the one it waits for has lost whole cycles, and one whose RPDOs leave after the
    next SYNC was seen has missed its deadline (:meth:`CycleClock.passed`): both counted on the bus's
    SYNCs, not on the wall clock.
"""

from __future__ import annotations

import threading
import time

SYNC_SOURCES = ("loop", "periodic")


class CycleClock:
    """The cycle of the bus, shared by the receive callbacks (Notifier thread), the SYNC observer
    (Notifier or sender thread) and the control loop.  ``lock`` also guards the master's feedback."""

    def __init__(self, n_tpdos: int):
        self.lock = threading.Lock()
        self._seen = threading.Condition(self.lock)
        self.event = threading.Event()            # every TPDO of the cycle is in
        self.n_tpdos = n_tpdos
        self.cycle = -1                           # SYNC index of the current cycle
        self.missing = 0
        self.count = 0                            # SYNCs sent or seen
        self.seen_at = float("nan")               # perf_counter() of the latest SYNC

    def begin(self, cycle: int | None = None) -> None:
        """A SYNC went out or was seen: cycle ``cycle`` (``None``: the next one) starts."""
        with self.lock:
            self.cycle = self.cycle + 1 if cycle is None else cycle
            self.missing = self.n_tpdos
            self.event.clear()
            self.seen_at = time.perf_counter()
            self.count += 1
            self._seen.notify_all()

    def received(self, rx_cycle, i: int, k: int) -> None:
        """TPDO ``k`` of drive ``i`` arrived (``rx_cycle``: the feedback's (n, 2) cycle stamps);
        the event is set when the cycle's last one is in."""
        with self.lock:
            first = rx_cycle[i, k] != self.cycle
            rx_cycle[i, k] = self.cycle
            if first:
                self.missing -= 1
                if self.missing <= 0:
                    self.event.set()

    def wait_sync(self, cycle: int, timeout_s: float) -> int | None:
        """Wait until SYNC ``cycle`` (or a later one) was seen; the latest SYNC's cycle, or ``None``
        on timeout."""
        with self._seen:
            if self._seen.wait_for(lambda: self.cycle >= cycle, max(timeout_s, 0.0)):
                return self.cycle
            return None

    def passed(self, cycle: int) -> bool:
        """Whether a SYNC after ``cycle``'s has been seen (its RPDOs now act one cycle late)."""
        return self.cycle > cycle

    def wait_feedback(self, timeout_s: float) -> bool:
        return self.event.wait(max(timeout_s, 0.0))
