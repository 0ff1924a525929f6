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
``auto``
    ``periodic`` where the interface has a kernel-timed cyclic task (SocketCAN's broadcast manager:
    ``LoggingBus.native_periodic``), ``loop`` elsewhere (python-can's ``virtual`` bus of the
    lock-step simulation, socketcand): no Python pause can delay a SYNC on a real SocketCAN bus, and
    the simulation keeps the cycle it needs.  ``controller/coexos.toml`` sets it.

Two buses (``bus_layout``): each has its own SYNC.  The loop's cycle is the first bus's; a TPDO is
stamped with the cycle of its own bus's latest SYNC (the cyclic tasks of the two buses need not be
in phase, and two receive threads need not deliver in order), and a cycle starts with the TPDOs
already stamped with it counted in.

A cycle's feedback is every synchronous TPDO of it: the drives' and the draw-wire module's (the
``others`` of :class:`CycleClock`, on the first bus).  A loop that went on without the module's would,
in the lock-step simulation, read its lengths one cycle late whenever the first bus's receive thread
was slower than the second's, and its SYNC would reach the bus log before that TPDO did.
"""

from __future__ import annotations

import threading
import time

SYNC_SOURCES = ("loop", "periodic", "auto")


class CycleClock:
    """The cycle of the bus, shared by the receive callbacks (Notifier thread), the SYNC observer
    (Notifier or sender thread) and the control loop.  ``lock`` also guards the master's feedback."""

    def __init__(self, rx_cycle, n_buses: int = 1, others: int = 0):
        """``rx_cycle``: the master's (n, 2) cycle stamps of each drive's TPDO1/TPDO2 (-1: never);
        ``others``: how many more synchronous TPDOs each cycle has on the first bus (the draw-wire module's)."""
        self.lock = threading.Lock()
        self._seen = threading.Condition(self.lock)
        self.event = threading.Event()            # every TPDO of the cycle is in
        self.rx_cycle = rx_cycle
        self.other_cycle = [-1] * others           # cycle stamp of each other TPDO
        self.cycle = -1                           # SYNC index of the current cycle (the first bus's)
        self.bus_cycles = [-1] * n_buses          # each bus's latest SYNC
        self.missing = 0
        self.count = 0                            # SYNCs sent or seen
        self.seen_at = float("nan")               # perf_counter() of the latest SYNC

    def begin(self, cycle: int | None = None, bus: int | None = None) -> None:
        """A SYNC went out or was seen: cycle ``cycle`` (``None``: the next one) starts -- on every bus
        (``bus=None``: the loop sends them all), or on bus ``bus`` (a cyclic task's SYNC seen)."""
        with self.lock:
            if bus is not None and bus > 0:
                self.bus_cycles[bus] += 1
                return
            self.cycle = self.cycle + 1 if cycle is None else cycle
            if bus is None:
                self.bus_cycles = [self.cycle] * len(self.bus_cycles)
            else:
                self.bus_cycles[0] = self.cycle
            self.missing = int((self.rx_cycle != self.cycle).sum()) + sum(c != self.cycle for c in self.other_cycle)
            self.event.clear()
            if self.missing <= 0:
                self.event.set()
            self.seen_at = time.perf_counter()
            self.count += 1
            self._seen.notify_all()

    def received(self, i: int, k: int, bus: int = 0) -> None:
        """TPDO ``k`` of drive ``i`` (on bus ``bus``) arrived, stamped with its bus's cycle; the event
        is set when the current cycle's last one is in."""
        with self.lock:
            stamp = self.bus_cycles[bus] if bus else self.cycle
            first = self.rx_cycle[i, k] != stamp
            self.rx_cycle[i, k] = stamp
            if first and stamp == self.cycle:
                self._one_in()

    def received_other(self, j: int) -> int:
        """Other TPDO ``j`` (first bus) arrived; returns the cycle it is stamped with."""
        with self.lock:
            if self.other_cycle[j] != self.cycle:
                self.other_cycle[j] = self.cycle
                self._one_in()
            return self.cycle

    def _one_in(self) -> None:
        """One more of the current cycle's TPDOs is in (``lock`` held); the event when it was the last."""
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
