"""The simulated device's in-process bus: python-can's virtual bus, made cheap per frame.

``can.interfaces.virtual.VirtualBus`` deep-copies every frame for every receiver and queues it in
a ``queue.Queue``; with 16-20 frames per control cycle that was a third of the simulated device's
and of the master's bus time.  :class:`QuickVirtualBus` is the same bus (same channels: it talks
to plain virtual buses of the same channel name) that builds each receiver's copy with one
``can.Message(...)`` (its own ``bytearray`` of the data: a receiver still cannot change another's
frame) and queues it in a ``queue.SimpleQueue``.
"""

from __future__ import annotations

import queue
import time

import can
from can.interfaces import virtual


class QuickVirtualBus(virtual.VirtualBus):
    """``VirtualBus`` without the deep copy (see the module docstring); ``rx_queue_size`` is not
    supported (the queue is unbounded, as the default virtual bus's)."""

    def __init__(self, channel="channel-0", receive_own_messages: bool = False, **kwargs):
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)
        with virtual.channels_lock:                # before any traffic: nothing is queued yet
            fast = queue.SimpleQueue()
            self.channel[[q is self.queue for q in self.channel].index(True)] = fast
            self.queue = fast

    def send_many(self, msgs: list[can.Message]) -> None:
        for msg in msgs:
            self.send(msg)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        ts = msg.timestamp if self.preserve_timestamps else time.time()
        data = bytes(msg.data)
        for q in self.channel:
            if q is self.queue and not self.receive_own_messages:
                continue
            q.put(can.Message(timestamp=ts, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                              is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                              channel=self.channel_id, dlc=msg.dlc, data=bytearray(data), is_fd=msg.is_fd,
                              is_rx=q is not self.queue, bitrate_switch=msg.bitrate_switch,
                              error_state_indicator=msg.error_state_indicator))
