"""What the master's receive side keeps: the feedback snapshot and the error-frame listener.

Both live on python-can's Notifier thread; neither raises (a raising Notifier callback would stop
delivery for good): problems go to the master's fault queue (``bus.Master``'s ``_report``).
"""

from __future__ import annotations

import dataclasses

import can
import numpy as np

from coexos_id.control.safety import Fault

CAN_ERR_BUSOFF = 0x40            # socketcan error class (linux/can/error.h)
CAN_ERR_CRTL = 0x04


@dataclasses.dataclass
class Feedback:
    """One snapshot of the drives' feedback (raw integers) and its freshness."""
    statusword: np.ndarray         # (5,)
    torque_permille: np.ndarray    # (5,) counts of each joint's torque sensor (0x6077: per mille of rated)
    position_counts: np.ndarray    # (5,)
    velocity_counts_s: np.ndarray  # (5,)
    rx_cycle: np.ndarray           # (5, 2) cycle of the last TPDO1 / TPDO2 of each drive (-1: never)
    draw_wire_counts: np.ndarray   # (3,)
    draw_wire_cycle: int


class GuardedListener(can.Listener):
    """Error frames and receive errors -> faults; never raises."""

    def __init__(self, master):
        self.master = master

    def on_message_received(self, msg: can.Message) -> None:
        try:
            if msg.is_error_frame:
                cls = int(msg.arbitration_id)
                if cls & CAN_ERR_BUSOFF:
                    self.master._report(Fault.BUS_OFF, None, f"bus-off error frame (class 0x{cls:X})")
                else:
                    self.master._report(Fault.BUS_ERROR, None, f"error frame class 0x{cls:X} data {bytes(msg.data).hex()}")
        except Exception as e:
            self.master._report(Fault.BUS_ERROR, None, f"error-frame handler failed: {e!r}")

    def on_error(self, exc: Exception) -> None:
        try:
            self.master._report(Fault.BUS_ERROR, None, f"receive failed: {exc!r}")
        except Exception:
            pass
