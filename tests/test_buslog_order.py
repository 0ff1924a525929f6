"""The bus log's order: a frame the master sends is in the log before any answer to it.

On a bus that delivers at once (python-can's virtual bus, the simulated device in another thread) a
drive's TPDO to a SYNC can reach the log while ``send`` has not returned; logged after the send, the
SYNC then followed its own answers, and the log's decoder found the cycle's TPDOs missing (a two-bus
session's import interpolated R3-R5 once, session 15).  Deterministic: the stand-in bus answers inside
``send`` itself, the worst case of that race.
"""

import can
import pytest

from coexos_id.control.buslog import LoggingBus

TPDO1_R3 = 0x183


class AnsweringBus(can.BusABC):
    """Delivers each frame and has the drive answer it before ``send`` returns (into the same log)."""

    def __init__(self, log, fail=False):
        self.log, self.fail = log, fail
        super().__init__(channel="answering")

    def send(self, msg, timeout=None):
        if self.fail:
            raise can.CanError("bus off")
        if msg.arbitration_id == 0x80:
            self.log(can.Message(arbitration_id=TPDO1_R3, data=bytes(8), is_extended_id=False))

    def send_many(self, msgs):
        for m in msgs:
            self.send(m)

    def _recv_internal(self, timeout):
        return None, False


def test_a_sync_is_logged_before_the_drives_answer_it():
    logged = []
    bus = LoggingBus(AnsweringBus(logged.append), logged.append)
    bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    bus.send_many([can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)])
    bus.shutdown()
    assert [m.arbitration_id for m in logged] == [0x80, TPDO1_R3, 0x80, TPDO1_R3]
    assert not any(m.is_error_frame for m in logged)


def test_a_failed_send_leaves_an_error_frame_after_it_and_raises():
    logged = []
    bus = LoggingBus(AnsweringBus(logged.append, fail=True), logged.append)
    with pytest.raises(can.CanError):
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    with pytest.raises(can.CanError):
        bus.send_many([can.Message(arbitration_id=0x203, data=bytes(4), is_extended_id=False)])
    bus.shutdown()
    assert [(m.arbitration_id, m.is_error_frame) for m in logged] == [(0x80, False), (0x80, True),
                                                                      (0x203, False), (0x203, True)]
