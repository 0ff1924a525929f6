"""The bus log: every frame sent and received, to a BLF file written by its own thread.

:class:`LoggingBus` wraps the master's python-can bus and hands each frame it sends to the log;
received frames reach the log as a listener of the master's Notifier.  Neither does file I/O in the
caller's thread: frames go through a queue to :class:`BusLog`'s writer thread.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

import can

from coexos_id.control.cia402 import SYNC_COB_ID


BATCH_S = 0.01


class BusLog(can.Listener):
    """BLF log of every frame sent and received, written by its own thread.

    ``on_message_received`` (Notifier thread) and ``sent`` (any thread) only enqueue; ``close``
    drains the queue and stops the writer, which finalises the BLF file (it is only valid after).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._writer = can.BLFWriter(str(self.path))
        self.count = 0
        self.dropped = 0
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._run, name="blf-writer", daemon=True)
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        try:
            self._queue.put(msg)
        except Exception as e:                     # never raise in the Notifier thread
            self.errors.append(repr(e))

    def sent(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def on_error(self, exc: Exception) -> None:    # keeps the Notifier running; reported by the master
        pass

    def _run(self) -> None:
        """Write what is queued, then sleep ``BATCH_S``: ~100 wake-ups a second instead of one per
        frame, each of which would take the GIL from the control loop."""
        while True:
            batch = [self._queue.get()]
            while True:
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            for msg in batch:
                if msg is None:
                    return
                try:
                    # BLF channel 1, or 2 for the second bus of a two-bus layout (ChannelTag, LoggingBus's
                    # log_channel); an interface's own channel name is no channel number
                    msg.channel = msg.channel if type(msg.channel) is int else None
                    self._writer.on_message_received(msg)
                    self.count += 1
                except Exception as e:
                    self.dropped += 1
                    if len(self.errors) < 20:
                        self.errors.append(repr(e))
            time.sleep(BATCH_S)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=30)
        self._writer.stop()


class ChannelTag(can.Listener):
    """The bus log's listener on one bus: each received frame tagged with the bus's channel in the
    log (``None``: BLF channel 1, the only one of a single bus; ``1``: channel 2) before it is queued."""

    def __init__(self, log: BusLog, channel: int | None):
        self.log, self.channel = log, channel

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = self.channel
        self.log.on_message_received(msg)

    def on_error(self, exc: Exception) -> None:
        pass


class LoggingBus(can.BusABC):
    """A python-can bus that hands every frame it sends to a callback (the bus log), stamped with
    the send time, just before it goes out.  Send errors propagate to the caller (they are faults, never
    swallowed); the log then has an error frame after the frames that failed.

    ``on_sync``: called just before each SYNC frame goes out through :meth:`send` (the master's
    cycle, ``cycle.py``, when python-can's sender thread sends SYNC: before the drives can answer)."""

    def __init__(self, inner: can.BusABC, on_sent=None, log_channel: int | None = None):
        """``log_channel``: the frames' channel in the log (``None``: BLF channel 1; 1: channel 2)."""
        self.inner = inner
        self.on_sent = on_sent
        self.on_sync = None
        self.log_channel = log_channel
        self._lock = threading.Lock()            # the heartbeat thread and the loop share the inner bus
        self.channel_info = f"logged {getattr(inner, 'channel_info', inner)}"
        super().__init__(channel=getattr(inner, "channel", None))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.on_sync is not None and msg.arbitration_id == SYNC_COB_ID and not msg.is_extended_id:
            self.on_sync()
        with self._lock:
            self._logged_then_sent([msg], lambda: self.inner.send(msg, timeout))

    def send_many(self, msgs: list[can.Message]) -> None:
        """Send frames in order, in one write where the inner bus can (``send_many``)."""
        many = getattr(self.inner, "send_many", None)

        def write():
            if many is not None:
                many(msgs)
            else:
                for msg in msgs:
                    self.inner.send(msg)
        with self._lock:
            self._logged_then_sent(msgs, write)

    def _logged_then_sent(self, msgs: list[can.Message], write) -> None:
        """Log the frames, then ``write()`` them: logged before they go out, so that no answer to them
        (a drive's TPDO to a SYNC, on a bus that delivers at once) reaches the log first.  Where the
        write fails, an error frame follows them in the log and the error propagates."""
        for msg in msgs:
            self._log(msg)
        try:
            write()
        except can.CanError:
            self._log(can.Message(arbitration_id=msgs[0].arbitration_id, is_extended_id=msgs[0].is_extended_id,
                                  is_error_frame=True))
            raise

    def _log(self, msg: can.Message) -> None:
        if self.on_sent is not None:
            self.on_sent(can.Message(timestamp=time.time(), arbitration_id=msg.arbitration_id, channel=self.log_channel,
                                     is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                                     is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=bytearray(msg.data),
                                     is_fd=msg.is_fd, is_rx=False, bitrate_switch=msg.bitrate_switch,
                                     error_state_indicator=msg.error_state_indicator))

    @property
    def native_periodic(self) -> bool:
        """Whether the inner bus has a cyclic sender of its own (socketcan: the broadcast manager)."""
        return type(self.inner)._send_periodic_internal is not can.BusABC._send_periodic_internal

    def _send_periodic_internal(self, msgs, period, duration=None, autostart=True, modifier_callback=None):
        """The inner bus's own cyclic sender where it has one (socketcan: the kernel's broadcast
        manager, which no Python pause can stop; its frames reach the log as received frames, the
        kernel loops them back); else python-can's thread-based sender through :meth:`send`, logged."""
        if self.native_periodic:
            return self.inner.send_periodic(msgs, period, duration, store_task=False, autostart=autostart,
                                            modifier_callback=modifier_callback)
        return super()._send_periodic_internal(msgs, period, duration, autostart, modifier_callback)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), True

    @property
    def state(self):
        return self.inner.state

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


def largest_gaps(path: str | Path, cob_ids) -> dict[int, dict]:
    """Per COB-ID of ``cob_ids``: frames in the log at ``path`` (BLF, ASC, candump), the largest gap
    between two consecutive ones [s] and when it ended (s after the log's first frame).  For the
    master's heartbeat and SYNC of a whole session: below half the drives' consumer time, or a real
    drive would have stopped."""
    times: dict[int, list[float]] = {int(c): [] for c in cob_ids}
    t_first = None
    for msg in can.LogReader(str(path)):
        t_first = msg.timestamp if t_first is None else t_first
        if not msg.is_error_frame and msg.arbitration_id in times:
            times[msg.arbitration_id].append(msg.timestamp)
    out = {}
    for cid, t in times.items():
        t = sorted(t)
        gaps = [b - a for a, b in zip(t, t[1:])]
        k = max(range(len(gaps)), key=gaps.__getitem__) if gaps else None
        out[cid] = {"frames": len(t), "largest_gap_s": gaps[k] if gaps else None,
                    "at_s": t[k + 1] - t_first if gaps else None}
    return out
