"""Fault injection on the simulated bus: the ``--fault KIND@T[:ARG][/DURATION]`` specs and :class:`FaultyBus`.

Faults (T in seconds of SYNC time)
    ``frame_loss@T:P`` drop each frame the device sends or receives with probability P;
    ``delay@T:S`` delay the device's frames by S seconds; ``drive_fault@T:R2`` CiA 402 fault +
    EMCY 0x2310; ``emcy@T:R2`` an EMCY alone (``drive_fault@T:R2=0``: the fault without EMCY);
    ``heartbeat_stop@T:R4``; ``encoder_spike@T:R2[=RAD]`` one position sample off by RAD (0.2);
    ``bus_off@T`` (master side) sends fail and a bus-off error frame arrives; ``estop@T`` the e-stop
    node reports pressed; ``quick_stop@T:R2`` the drive quick-stops on its own (no EMCY, no fault
    bit: a local quick-stop input, or 0x6007 = 3 without the EMCY).  python-can's virtual interface never loses or delays frames, so the bus
    faults are done in :class:`FaultyBus`; the node faults by the device (``device.SimDevice``).
"""

from __future__ import annotations

import copy
import dataclasses
import heapq
import random
import threading
import time

import can

from coexos_id.control import cia402
from coexos_id.model import names

FAULT_KINDS = ("frame_loss", "delay", "drive_fault", "emcy", "heartbeat_stop", "encoder_spike", "bus_off", "estop",
               "quick_stop")
MASTER_SIDE = ("bus_off",)


@dataclasses.dataclass(frozen=True)
class FaultSpec:
    kind: str
    t_s: float
    joint: str | None = None
    value: float | None = None
    duration_s: float | None = None

    @staticmethod
    def parse(text: str) -> "FaultSpec":
        """``KIND@T[:ARG][/DURATION]``, e.g. ``drive_fault@2:R2``, ``frame_loss@1:0.2/0.5``,
        ``encoder_spike@3:R2=0.3``."""
        try:
            kind, rest = text.split("@", 1)
            dur = None
            if "/" in rest:
                rest, d = rest.split("/", 1)
                dur = float(d)
            arg = None
            if ":" in rest:
                rest, arg = rest.split(":", 1)
            t = float(rest)
        except ValueError:
            raise ValueError(f"fault {text!r}: expected KIND@T[:ARG][/DURATION], e.g. drive_fault@2:R2") from None
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault {text!r}: unknown kind {kind!r} (kinds: {', '.join(FAULT_KINDS)})")
        joint = value = None
        if kind in ("drive_fault", "emcy", "heartbeat_stop", "encoder_spike", "quick_stop"):
            if arg is None:
                raise ValueError(f"fault {text!r}: {kind} needs a joint, e.g. {kind}@{t:g}:R2")
            joint, _, v = arg.partition("=")
            if joint not in names.ACTIVE_JOINTS:
                raise ValueError(f"fault {text!r}: unknown joint {joint!r} ({', '.join(names.ACTIVE_JOINTS)})")
            value = float(v) if v else None
        elif kind in ("frame_loss", "delay"):
            if arg is None:
                raise ValueError(f"fault {text!r}: {kind} needs a value (probability or seconds)")
            value = float(arg)
            if kind == "frame_loss" and not 0.0 <= value <= 1.0:
                raise ValueError(f"fault {text!r}: loss probability must be in [0, 1]")
        if t < 0 or (dur is not None and dur <= 0):
            raise ValueError(f"fault {text!r}: time must be >= 0 and duration > 0")
        return FaultSpec(kind, t, joint, value, dur)

    @property
    def text(self) -> str:
        """The ``KIND@T[:ARG][/DURATION]`` form (parses back to an equal spec)."""
        arg = self.joint or ""
        if self.value is not None:
            arg = f"{arg}={self.value!r}" if self.joint else repr(self.value)
        out = f"{self.kind}@{self.t_s!r}" + (f":{arg}" if arg else "")
        return out + (f"/{self.duration_s!r}" if self.duration_s is not None else "")

    def active(self, t_s: float) -> bool:
        return t_s >= self.t_s and (self.duration_s is None or t_s < self.t_s + self.duration_s)


class SyncClock:
    """SYNC time shared by the fault injectors of one device: count x period."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.count = 0

    @property
    def t_s(self) -> float:
        return self.count * self.period_s


class FaultyBus(can.BusABC):
    """A python-can bus wrapper that loses, delays or refuses frames on schedule.

    ``count_sync``: this wrapper advances the shared clock on every SYNC it sees (exactly one
    wrapper per clock should).
    """

    def __init__(self, inner: can.BusABC, faults=(), clock: SyncClock | None = None, *, count_sync: bool = False,
                 seed: int = 0):
        self.inner = inner
        self.faults = list(faults)
        self._kinds = frozenset(f.kind for f in self.faults)     # per frame: most kinds never occur
        self.clock = clock or SyncClock(1e-3)
        self.count_sync = count_sync
        self.rng = random.Random(seed)
        self.dropped = 0
        self.delayed = 0
        self._busoff_reported = False
        self._heap: list = []
        self._cv = threading.Condition()
        self._stop = False
        self._delay_thread = None
        self.channel_info = f"faulty {getattr(inner, 'channel_info', inner)}"
        super().__init__(channel=getattr(inner, "channel", None))

    def _active(self, kind: str):
        if kind not in self._kinds:
            return None
        t = self.clock.t_s
        for f in self.faults:
            if f.kind == kind and f.active(t):
                return f
        return None

    def _lose(self) -> bool:
        f = self._active("frame_loss")
        if f is not None and self.rng.random() < f.value:
            self.dropped += 1
            return True
        return False

    def _admit(self, msg: can.Message) -> bool:
        """Whether ``msg`` goes out now (else it is lost or delayed); raises when the bus is off."""
        if self._active("bus_off") is not None:
            raise can.CanOperationError("bus off (injected): the CAN controller refuses to transmit")
        if self.count_sync and msg.arbitration_id == cia402.SYNC_COB_ID:
            self.clock.count += 1
        if self._lose():
            return False
        f = self._active("delay")
        if f is not None:
            self.delayed += 1
            self._schedule(time.perf_counter() + f.value, copy.copy(msg))
            return False
        return True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._admit(msg):
            self.inner.send(msg, timeout)

    def send_many(self, msgs: list[can.Message]) -> None:
        """Frames in order, each lost, delayed or sent as :meth:`send` would; the inner bus's
        ``send_many`` for the rest, where it has one."""
        out = [msg for msg in msgs if self._admit(msg)]
        many = getattr(self.inner, "send_many", None)
        if many is not None:
            many(out)
        else:
            for msg in out:
                self.inner.send(msg)

    def _schedule(self, when: float, msg) -> None:
        with self._cv:
            if self._delay_thread is None:
                self._delay_thread = threading.Thread(target=self._run_delays, name="frame-delay", daemon=True)
                self._delay_thread.start()
            heapq.heappush(self._heap, (when, id(msg), msg))
            self._cv.notify()

    def _run_delays(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._heap or self._heap[0][0] > time.perf_counter()):
                    wait = self._heap[0][0] - time.perf_counter() if self._heap else None
                    self._cv.wait(timeout=wait)
                if self._stop:
                    return
                _, _, msg = heapq.heappop(self._heap)
            try:
                self.inner.send(msg)
            except can.CanError:
                pass

    def _recv_internal(self, timeout):
        if self._active("bus_off") is not None and not self._busoff_reported:
            self._busoff_reported = True          # the controller's error frame (socketcan: CAN_ERR_BUSOFF)
            return can.Message(timestamp=time.time(), arbitration_id=0x40, is_error_frame=True,
                               is_extended_id=False, data=bytes(8), dlc=8), True
        msg = self.inner.recv(timeout)
        if msg is None:
            return None, True
        if self.count_sync and msg.arbitration_id == cia402.SYNC_COB_ID:
            self.clock.count += 1                 # bus time: every SYNC on the wire, lost or not
        if self._active("bus_off") is not None:
            return None, True
        if self._lose():
            return None, True
        return msg, True

    def shutdown(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        super().shutdown()
        self.inner.shutdown()
