"""The emulated CANopen nodes of the simulated device: five CiA 402 drives and the CiA 401
draw-wire module, each a ``canopen.LocalNode`` with the object dictionary of ``controller/*.eds``.

A drive is a torque source with a holding brake: it follows the CiA 402 state machine driven by
the controlword, applies ``target torque x rated torque`` (limited by its 0x6072) only when
OPERATION ENABLED in cyclic synchronous torque mode, and answers SYNC with its TPDOs (statusword,
torque actual, position and velocity actual in the units of the profile).
"""

from __future__ import annotations

import logging

import can
import canopen
import numpy as np

from coexos_id.control import cia402

log = logging.getLogger(__name__)

# EMCY error codes the emulated drives send (CiA 301 / 402)
EMCY_OVERCURRENT, EMCY_TEMPERATURE, EMCY_HEARTBEAT, EMCY_PARAMETER = 0x2310, 0x4310, 0x8130, 0x6320


class _SyncTimeNmt(canopen.nmt.NmtSlave):
    """NMT slave whose heartbeat producer runs on SYNC time (lock-step simulation) instead of a
    wall-clock thread: the device sends it from its SYNC handler."""

    def __init__(self, node_id, local_node):
        super().__init__(node_id, local_node)
        self.period_ms = 0
        self.silent = False

    def start_heartbeat(self, heartbeat_time_ms: int):
        self.period_ms = int(heartbeat_time_ms)

    def stop_heartbeat(self):
        self.silent = True


def _sync_time_nmt(node: canopen.LocalNode) -> _SyncTimeNmt:
    old = node.nmt
    new = _SyncTimeNmt(node.id, node)
    node.nmt = new
    node._write_callbacks = [new.on_write if cb == old.on_write else cb for cb in node._write_callbacks]
    return new


class SimDrive:
    """One CiA 402 drive: a canopen LocalNode with the drive's state machine, brake and sensors."""

    def __init__(self, joint, index: int, network: canopen.Network, eds: str, *, motor_rated_torque_nm=None,
                 sync_time: bool = False):
        self.joint, self.index = joint, index
        self.node = canopen.LocalNode(joint.node_id, eds)
        if sync_time:
            _sync_time_nmt(self.node)
        network.add_node(self.node)
        self.state = cia402.SWITCH_ON_DISABLED
        self.mode = 0
        self.controlword = 0
        self.target = 0
        self.fault_cause = False
        self.silent = False
        self.spike_rad = 0.0
        self.rated_mnm = int(round(1000 * (joint.motor_rated_torque_nm if motor_rated_torque_nm is None
                                           else motor_rated_torque_nm)))
        self.max_torque_pm = 1000
        self.ready = False
        self.position = self.velocity = 0
        self.torque_pm = 0
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        try:                                      # 0x1016:1 as the EDS has it, then as the master writes it
            self.consumer_timeout_ms = int(self.node.sdo[cia402.CONSUMER_HEARTBEAT][1].raw) & 0xFFFF
        except (KeyError, canopen.SdoAbortedError):
            self.consumer_timeout_ms = 0

    @property
    def rated_nm(self) -> float:
        return self.rated_mnm * 1e-3 * self.joint.gear_ratio

    def statusword(self) -> int:
        return cia402.STATUSWORD_OF[self.state] | 0x0200

    def _on_read(self, index, subindex, od):
        return {cia402.STATUSWORD: self.statusword(), cia402.MODES_DISPLAY: self.mode,
                cia402.POSITION_ACTUAL: self.position, cia402.VELOCITY_ACTUAL: self.velocity,
                cia402.TORQUE_ACTUAL: self.torque_pm, cia402.MOTOR_RATED_TORQUE: self.rated_mnm}.get(index)

    def _on_write(self, index, subindex, od, data):
        if index == cia402.MODES_OF_OPERATION:
            mode = int.from_bytes(data, "little", signed=True)
            if mode not in (0, cia402.CST):
                raise canopen.SdoAbortedError(0x06090030)        # value range exceeded
            self.mode = mode
        elif index == cia402.CONTROLWORD:
            self.apply_controlword(int.from_bytes(data, "little"))
        elif index == cia402.MAX_TORQUE:
            self.max_torque_pm = int.from_bytes(data, "little")
        elif index == cia402.CONSUMER_HEARTBEAT and subindex == 1:
            self.consumer_timeout_ms = int.from_bytes(data, "little") & 0xFFFF
        elif index == cia402.MOTOR_RATED_TORQUE:
            raise canopen.SdoAbortedError(0x06010002)            # read only on this drive

    def apply_controlword(self, cw: int) -> None:
        edge = bool(cw & 0x80) and not (self.controlword & 0x80)
        self.controlword = cw
        new = cia402.drive_transition(self.state, cw, fault_reset_edge=edge, fault_cause=self.fault_cause)
        if new == cia402.ENABLED and self.mode != cia402.CST:
            new = self.state                      # refuses to enable without the torque mode set
        self.state = new

    def fault(self, code: int, emcy: bool = True) -> None:
        if self.state not in (cia402.FAULT, cia402.FAULT_REACTION):
            self.state = cia402.FAULT
        if not emcy:
            return
        try:
            self.node.emcy.send(code, 0x01)
        except can.CanError:
            pass

    def on_operational(self) -> None:
        """NMT start: adopt the PDO configuration the master wrote."""
        try:
            self.node.tpdo.read()
            self.node.rpdo.read()
            cia402.check_layout(self.node.tpdo[1], cia402.TPDO_MAPPING[0], cia402.TPDO1)
            cia402.check_layout(self.node.tpdo[2], cia402.TPDO_MAPPING[1], cia402.TPDO2)
            cia402.check_layout(self.node.rpdo[1], cia402.RPDO_MAPPING[0], cia402.RPDO1)
            self.ready = True
        except (ValueError, KeyError) as e:
            log.warning("drive %s: unexpected PDO mapping (%s)", self.joint.name, e)
            self.ready = False
            self.fault(EMCY_PARAMETER)

    def latch_rpdo(self) -> None:
        rp = self.node.rpdo[1]
        if rp.is_received:
            rp.is_received = False
            cw, self.target = cia402.RPDO1.unpack_from(rp.data)
            if cw != self.controlword or cw & 0x80:
                self.apply_controlword(cw)
        if self.state == cia402.QUICK_STOP:       # quick stop option 2: stop, then SWITCH ON DISABLED
            self.state = cia402.SWITCH_ON_DISABLED

    def torque_nm(self) -> float:
        if self.state != cia402.ENABLED or self.mode != cia402.CST:
            return 0.0
        pm = max(-self.max_torque_pm, min(self.max_torque_pm, self.target))
        return pm * 1e-3 * self.rated_nm

    def braked(self) -> bool:
        return self.state != cia402.ENABLED

    def tpdo_frames(self) -> list[tuple[int, bytes]]:
        """``[(COB-ID, data)]`` of the drive's TPDOs for this SYNC (none unless it is OPERATIONAL)."""
        if self.silent or not self.ready or self.node.nmt.state != "OPERATIONAL":
            return []
        return [(0x180 + self.node.id, cia402.TPDO1.pack(self.statusword(), self.torque_pm)),
                (0x280 + self.node.id, cia402.TPDO2.pack(self.position, self.velocity))]


def sample_all(drives: list[SimDrive], q, w, tau_sensor) -> None:
    """Latch every drive's feedback (position, velocity, torque sensor; an injected encoder spike
    once) in the units of its TPDOs: one pass of the unit conversions for all drives (the SYNC
    handler's path to the TPDOs)."""
    cpr = np.array([d.joint.encoder_counts_per_rev for d in drives], float)
    dirn = np.array([d.joint.direction for d in drives], float)
    zero = np.array([d.joint.zero_offset_counts for d in drives], float)
    spike = np.array([d.spike_rad for d in drives])
    pos = cia402.rad_to_counts(np.asarray(q, float) + spike, cpr, dirn, zero).tolist()
    vel = cia402.rad_s_to_counts_s(w, cpr, dirn).tolist()
    tq = cia402.torque_to_permille(tau_sensor, [d.rated_nm for d in drives]).tolist()
    for d, p, v, t in zip(drives, pos, vel, tq):
        d.position, d.velocity, d.torque_pm, d.spike_rad = p, v, t, 0.0


class SimDrawWire:
    """The CiA 401 module of the draw-wire sensors: d1-d3 as 16-bit counts on SYNC."""

    def __init__(self, profile, network: canopen.Network, sync_time: bool = False):
        self.dw = profile.draw_wire
        self.node = canopen.LocalNode(self.dw.node_id, str(self.dw.eds))
        if sync_time:
            _sync_time_nmt(self.node)
        network.add_node(self.node)
        self.ready = False

    def on_operational(self) -> None:
        try:
            self.node.tpdo.read()
            cia402.check_layout(self.node.tpdo[1], cia402.DRAW_WIRE_MAPPING, cia402.DRAW_WIRE)
            self.ready = True
        except (ValueError, KeyError):
            self.ready = False

    def tpdo_frames(self, d_m) -> list[tuple[int, bytes]]:
        """``[(COB-ID, data)]`` of the module's TPDO with the lengths ``d_m`` [m] (none unless OPERATIONAL)."""
        if not self.ready or self.node.nmt.state != "OPERATIONAL":
            return []
        counts = np.clip(np.rint(np.asarray(d_m[:3]) / self.dw.m_per_count), -32768, 32767).astype(int)
        return [(0x180 + self.node.id, cia402.DRAW_WIRE.pack(*counts))]
