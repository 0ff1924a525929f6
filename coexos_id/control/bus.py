"""CANopen master of the five CiA 402 drives (and the draw-wire module) on any python-can bus.

Everything protocol-level goes through the ``canopen`` library: NMT, SDO configuration (mode 10
cyclic synchronous torque, PDO mapping, heartbeats, quick-stop reactions, the drives' own torque
limit), SYNC, PDO reception callbacks, EMCY callbacks, heartbeat callbacks.  What the library does
not have is written here: a heartbeat-timeout watchdog (``safety.HeartbeatWatchdog``), bus-error and
bus-off detection from error frames, fast fixed-layout PDO codecs (checked against canopen's map
after configuration), and the bus log.

Threads: python-can's Notifier thread runs every receive callback; each one is guarded (a raising
Notifier callback would stop delivery for good) and only stores numbers and flags.  The control
loop thread calls :meth:`Master.sync` (or, with ``[bus] sync_source = "periodic"``, waits for the
interface's cyclic SYNC: :meth:`Master.wait_sync`; ``cycle.py``), :meth:`Master.wait_feedback`,
:meth:`Master.snapshot` and :meth:`Master.command`; none of them does file I/O.  Frames sent and received are handed to
:class:`buslog.BusLog` through a queue; its writer thread writes the BLF file, finalised by ``close``.
"""

from __future__ import annotations

import time

import can
import canopen
import numpy as np

from coexos_id.control import bus_layout, cia402
from coexos_id.control.buslog import BusLog, ChannelTag, LoggingBus
from coexos_id.control.cycle import CycleClock
from coexos_id.control.drive_config import MasterError, configure_comm, configure_drive, configure_pdos
from coexos_id.control.feedback import Feedback, GuardedListener
from coexos_id.control.profile import DeviceProfile
from coexos_id.control.safety import EStopInput, Fault, HeartbeatWatchdog
from coexos_id.model import names


class Master:
    """The controller's end of the bus."""

    def __init__(self, profile: DeviceProfile, bus, *, bus_log: BusLog | None = None,
                 estop: EStopInput | None = None, sdo_timeout_s: float = 1.0, sync_time: bool = False):
        """``bus``: a python-can bus, or one per channel of the profile's ``[bus] layout`` (a list;
        ``bus_layout``).  ``sync_time``: watchdogs run on SYNC time (cycle x period) instead of the
        wall clock -- for the lock-step simulation, whose cycles do not take their nominal time."""
        self.profile = profile
        self.sync_time = sync_time
        self.bus_log = bus_log
        self.estop = estop
        self.sdo_timeout_s = sdo_timeout_s
        self.joints = profile.joints
        self.n = len(self.joints)
        self.rated = profile.rated_torque_nm
        self._raw_buses = tuple(bus) if isinstance(bus, (list, tuple)) else (bus,)
        self.network: canopen.Network | None = None      # the first channel's (draw-wire, e-stop)
        self.networks: list[canopen.Network] = []        # one per channel
        self.nodes: list[canopen.RemoteNode] = []
        self.draw_node: canopen.RemoteNode | None = None
        n_hb = self.n + (profile.draw_wire is not None)
        self.watchdog = HeartbeatWatchdog(n_hb, profile.bus.heartbeat_timeout_ms * 1e-3)
        self._fb = Feedback(np.zeros(self.n, np.int64), np.zeros(self.n, np.int64), np.zeros(self.n, np.int64),
                            np.zeros(self.n, np.int64), np.full((self.n, 2), -1, np.int64),
                            np.zeros(3, np.int64), -1)
        self._bus_of = bus_layout.joint_buses(profile)
        self.clock = CycleClock(self._fb.rx_cycle, bus_layout.n_buses(profile),   # SYNC index, TPDOs missing
                                others=int(profile.draw_wire is not None))
        self._lock = self.clock.lock
        self.periodic_sync = False                # SYNC from the interface's cyclic task (connect)
        self._sync_running = False
        self._pending: list[tuple[Fault, str | None, str]] = []
        self._heartbeat_task = None               # the first channel's; the others' in _more_heartbeats
        self._more_heartbeats: list = []
        self.emcy_log: list[tuple[float, str, int, int]] = []

    @property
    def _cycle(self) -> int:
        return self.clock.cycle

    @property
    def sync_count(self) -> int:
        """SYNCs sent by the loop or seen from the periodic task."""
        return self.clock.count

    def now(self) -> float:
        """The clock of the watchdogs [s]: wall clock, or SYNC time in the lock-step simulation."""
        if self.sync_time:
            return max(self.clock.cycle, 0) * self.profile.bus.period_s
        return time.perf_counter()

    # -- faults from callbacks -----------------------------------------------------------------
    def _report(self, fault: Fault, joint: str | None, detail: str) -> None:
        with self._lock:
            self._pending.append((fault, joint, detail))

    def pending(self) -> list[tuple[Fault, str | None, str]]:
        """Faults reported by receive callbacks since the last call."""
        with self._lock:
            out, self._pending = self._pending, []
        return out

    # -- setup ---------------------------------------------------------------------------------
    def _open_networks(self) -> None:
        """One canopen network per channel, each on a :class:`LoggingBus` (BLF channel 1, 2)."""
        want = bus_layout.n_buses(self.profile)
        if len(self._raw_buses) != want:
            raise MasterError(f"{self.profile.path}: [bus] layout = {self.profile.bus.layout!r} needs {want} CAN "
                              f"bus(es), {len(self._raw_buses)} given")
        on_sent = self.bus_log.sent if self.bus_log is not None else None
        for b, raw in enumerate(self._raw_buses):
            net = canopen.Network(LoggingBus(raw, on_sent, log_channel=b or None))
            net.NOTIFIER_CYCLE = 0.05             # receive timeout per Notifier turn: a prompt disconnect
            if self.bus_log is not None:          # logged before canopen's dispatch hands it to the master
                net.listeners.insert(0, ChannelTag(self.bus_log, b or None))    # (no SYNC the master
            net.listeners.append(GuardedListener(self))                         # sends on it is logged first)
            self.networks.append(net)
        self.network = self.networks[0]
        for b, net in enumerate(self.networks):   # the loop's cycle is the first channel's SYNC
            self._observe_sync(net, b)

    def connect(self) -> None:
        self._open_networks()
        on_bus = bus_layout.joint_buses(self.profile)
        for i, j in enumerate(self.joints):
            node = canopen.RemoteNode(j.node_id, str(self.profile.drive_eds))
            node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
            self.networks[on_bus[i]].add_node(node)
            node.nmt.add_heartbeat_callback(self._heartbeat_cb(i))
            node.emcy.add_callback(self._emcy_cb(j.name))
            self.nodes.append(node)
        if self.profile.draw_wire is not None:
            dw = self.profile.draw_wire
            self.draw_node = canopen.RemoteNode(dw.node_id, str(dw.eds))
            self.draw_node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
            self.network.add_node(self.draw_node)
            self.draw_node.nmt.add_heartbeat_callback(self._heartbeat_cb(self.n))
            self.draw_node.emcy.add_callback(self._emcy_cb("draw-wire"))
        if self.estop is not None and self.profile.estop is not None:
            estop = self.estop

            def on_estop(can_id, data, timestamp):
                try:
                    estop.on_frame(bytes(data), self.now())
                except Exception as e:
                    self._report(Fault.ESTOP, None, f"e-stop frame handler failed: {e!r}")
            self.network.subscribe(self.profile.estop.cob_id, on_estop)
        for cob_id in sorted({j.torque_sensor_cob_id for j in self.joints if j.torque_sensor == "node"}):
            for net in self.networks:             # the sensor node may sit on either channel
                net.subscribe(cob_id, self._sensor_node_cb(cob_id))
        for net in self.networks:
            net.connect()

    def _observe_sync(self, net: canopen.Network, b: int) -> None:
        """``sync_source = "periodic"``: where the master sees each SYNC of the cyclic task (``cycle.py``).
        On SYNC time (lock-step simulation) a thread-based timer would run on the wall clock, not the
        simulation's: there the loop keeps sending SYNC unless the interface has its own cyclic task."""
        logged = net.bus
        if b == 0:
            source = self.profile.bus.sync_source
            self.periodic_sync = ((source == "periodic" and (logged.native_periodic or not self.sync_time))
                                  or (source == "auto" and logged.native_periodic))
        if not self.periodic_sync:
            return
        if logged.native_periodic:                # the kernel loops the broadcast manager's frames back

            def on_sync(can_id, data, timestamp) -> None:
                try:
                    self.clock.begin(bus=b)
                except Exception as e:
                    self._report(Fault.BUS_ERROR, None, f"SYNC handler failed: {e!r}")
            net.subscribe(cia402.SYNC_COB_ID, on_sync)
        else:                                     # python-can's sender thread, just before it sends
            logged.on_sync = lambda: self.clock.begin(bus=b)

    def _sensor_node_cb(self, cob_id: int):
        """A separate torque-sensor node's PDO: each joint wired to it reads its INTEGER16."""
        picks = [(i, j.torque_sensor_byte) for i, j in enumerate(self.joints)
                 if j.torque_sensor == "node" and j.torque_sensor_cob_id == cob_id]
        fb = self._fb

        def cb(can_id, data, timestamp) -> None:
            try:
                for i, off in picks:
                    fb.torque_permille[i] = int.from_bytes(bytes(data[off:off + 2]), "little", signed=True)
            except Exception as e:
                self._report(Fault.BUS_ERROR, None, f"torque-sensor PDO 0x{cob_id:X} decode failed: {e!r}")
        return cb

    def _heartbeat_cb(self, i: int):
        def cb(state: int) -> None:
            try:
                self.watchdog.beat(i, int(state), self.now())
            except Exception as e:
                self._report(Fault.HEARTBEAT, None, f"heartbeat handler failed: {e!r}")
        return cb

    def _emcy_cb(self, joint: str):
        def cb(err) -> None:
            try:
                self.emcy_log.append((time.perf_counter(), joint, int(err.code), int(err.register)))
                if err.code & 0xFF00:          # 0x00xx is "error reset / no error"
                    self._report(Fault.EMCY, joint if joint in names.ACTIVE_JOINTS else None,
                                 f"EMCY 0x{err.code:04X} ({err.get_desc()}), error register 0x{err.register:02X}")
            except Exception as e:
                self._report(Fault.EMCY, None, f"EMCY handler failed: {e!r}")
        return cb

    def _nodes_with_names(self):
        out = [(j.name, node) for j, node in zip(self.joints, self.nodes)]
        if self.draw_node is not None:
            out.append(("draw-wire", self.draw_node))
        return out

    def configure(self) -> None:
        """NMT pre-operational, then every SDO the session relies on; verified by reading back."""
        b = self.profile.bus
        for net in self.networks:
            net.nmt.state = "PRE-OPERATIONAL"   # broadcast; nodes left operational by a crash stop their PDOs
        time.sleep(0.02)
        for name, node in self._nodes_with_names():
            try:
                dev = node.sdo[cia402.DEVICE_TYPE].raw
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as e:
                raise MasterError(f"{name} (node {node.id}) does not answer SDO ({e}): check power, wiring, "
                                  f"termination, the node id and the bit rate ({b.bitrate} bit/s)") from None
            want = cia402.DEVICE_TYPE_IO if name == "draw-wire" else cia402.DEVICE_TYPE_DRIVE
            if dev & 0xFFFF != want:
                raise MasterError(f"{name} (node {node.id}): device type 0x{dev:08X} is not a CiA {want:X} device")
        for j, node in zip(self.joints, self.nodes):
            configure_drive(self.profile, j, node)
            self._tpdo_callbacks(node, 2)
        if self.draw_node is not None:
            configure_pdos(self.profile, self.draw_node, "tpdo", (cia402.DRAW_WIRE_MAPPING,), "draw-wire")
            configure_comm(self.profile, self.draw_node, "draw-wire")
            self._tpdo_callbacks(self.draw_node, 1)

    def _tpdo_callbacks(self, node, n: int) -> None:
        for k in range(n):
            node.tpdo.map[k + 1].add_callback(self._tpdo_cb(node, k))

    def _tpdo_cb(self, node, k: int):
        fb = self._fb
        if node is self.draw_node:
            def cb(pdo_map) -> None:
                try:
                    fb.draw_wire_counts[:] = cia402.DRAW_WIRE.unpack_from(pdo_map.data)
                    fb.draw_wire_cycle = self.clock.received_other(0)
                except Exception as e:
                    self._report(Fault.BUS_ERROR, None, f"draw-wire TPDO decode failed: {e!r}")
            return cb
        i = self.nodes.index(node)
        codec = (cia402.TPDO1, cia402.TPDO2)[k]
        own_sensor = self.joints[i].torque_sensor != "node"      # else the sensor node's PDO fills it
        bus = self._bus_of[i]

        def cb(pdo_map) -> None:
            try:
                a, b = codec.unpack_from(pdo_map.data)
                if k == 0:
                    fb.statusword[i] = a
                    if own_sensor:
                        fb.torque_permille[i] = b
                else:
                    fb.position_counts[i], fb.velocity_counts_s[i] = a, b
                self.clock.received(i, k, bus)
            except Exception as e:
                self._report(Fault.BUS_ERROR, self.joints[i].name, f"TPDO{k + 1} decode failed: {e!r}")
        return cb

    def start(self) -> None:
        """Master heartbeat on, every node NMT OPERATIONAL; wait for their heartbeats."""
        b = self.profile.bus
        self._heartbeat_task, *self._more_heartbeats = [
            net.send_periodic(0x700 + b.master_node_id, [cia402.NMT_OPERATIONAL], b.master_heartbeat_ms * 1e-3)
            for net in self.networks]
        for _, node in self._nodes_with_names():
            node.nmt.state = "OPERATIONAL"
        # On SYNC time (lock-step simulation) heartbeats come with the SYNCs: the loop's watchdog,
        # armed below, checks them from its first cycles.
        t_end = time.perf_counter() + (0.0 if self.sync_time else b.boot_timeout_s)
        while not self.sync_time and time.perf_counter() < t_end:
            missing = [name for k, (name, _) in enumerate(self._nodes_with_names())
                       if np.isnan(self.watchdog.last_beat(k))]
            states_ok = not self.watchdog.check(self.now(), stale=False)
            if not missing and states_ok:
                break
            time.sleep(0.005)
        if not self.sync_time and time.perf_counter() >= t_end:
            problems = self.watchdog.check(self.now(), stale=False)
            names_ = [n for n, _ in self._nodes_with_names()]
            raise MasterError("nodes not operational after NMT start: " + (", ".join(
                f"{names_[i]}: {why}" for i, why in problems) or ", ".join(missing) + " sent no heartbeat"))
        self.watchdog.arm(self.now())
        if self.estop is not None:
            self.estop.arm(self.now())

    # -- cyclic --------------------------------------------------------------------------------
    def sync(self, cycle: int) -> None:
        """Start cycle ``cycle``: send SYNC (``sync_source = "loop"``).  Raises ``can.CanError`` on a
        send failure."""
        self.clock.begin(cycle)
        for net in self.networks:                 # each channel has its own SYNC
            net.sync.transmit()

    def start_sync(self) -> None:
        """``sync_source = "periodic"``: start the interface's cyclic SYNC (its first frame is cycle 0).
        Raises ``can.CanError`` when the interface refuses."""
        if self.periodic_sync and not self._sync_running:
            self._sync_running = True
            for net in self.networks:
                net.sync.start(self.profile.bus.period_s)

    def stop_sync(self) -> None:
        """Stop the cyclic SYNC (no-op without one)."""
        if self._sync_running:
            self._sync_running = False
            for net in self.networks:
                net.sync.stop()

    def wait_sync(self, cycle: int, timeout_s: float) -> int | None:
        """Wait for SYNC ``cycle`` of the cyclic task; the latest SYNC's cycle (above ``cycle``: whole
        cycles were lost), ``None`` on timeout."""
        return self.clock.wait_sync(cycle, timeout_s)

    def sync_passed(self, cycle: int) -> bool:
        """Whether the SYNC after ``cycle``'s was already seen (RPDOs sent now miss their cycle)."""
        return self.clock.passed(cycle)

    def heartbeat(self) -> None:
        """The master's heartbeat from the control loop -- on SYNC time (lock-step simulation) only,
        where the drives' consumer watchdog counts SYNC time too; its first call ends the periodic
        task.  In real time the periodic task of :meth:`start` (the interface's own, kernel-timed
        where it has one: ``LoggingBus``) sends it until :meth:`close`: a Python pause cannot stop it."""
        if not self.sync_time:
            return
        for task in [self._heartbeat_task, *self._more_heartbeats]:
            if task is not None:
                task.stop()
        self._heartbeat_task, self._more_heartbeats = None, []
        for net in [self.network, *self.networks[1:]]:      # on every channel
            net.send_message(0x700 + self.profile.bus.master_node_id, bytes([cia402.NMT_OPERATIONAL]))

    def wait_feedback(self, timeout_s: float) -> bool:
        """Wait until every TPDO of this cycle arrived (the drives' and the draw-wire module's); ``False`` on timeout."""
        return self.clock.wait_feedback(timeout_s)

    def snapshot(self) -> Feedback:
        fb = self._fb
        with self._lock:
            return Feedback(fb.statusword.copy(), fb.torque_permille.copy(), fb.position_counts.copy(),
                            fb.velocity_counts_s.copy(), fb.rx_cycle.copy(), fb.draw_wire_counts.copy(),
                            fb.draw_wire_cycle)

    def command(self, controlwords, torque_permille) -> None:
        """RPDO1 of every drive: controlword and target torque, in one write where the bus can
        (``LoggingBus.send_many``; canopen's send_message, for all five at once).  Raises ``can.CanError``."""
        pack = cia402.RPDO1.pack
        frames = [can.Message(arbitration_id=0x200 + node.id, data=pack(int(cw), int(tq)), is_extended_id=False)
                  for node, cw, tq in zip(self.nodes, controlwords, torque_permille)]
        if len(self.networks) == 1:
            per_bus = [frames]
        else:
            per_bus = [[f for f, node in zip(frames, self.nodes) if node.network is net] for net in self.networks]
        for net, out in zip(self.networks, per_bus):
            with net.send_lock:
                net.bus.send_many(out)
            net.check()

    # -- shutdown ------------------------------------------------------------------------------
    def close(self) -> list[str]:
        """Disable the drives, NMT pre-operational, stop the heartbeat and disconnect.  Best effort:
        returns the problems met (the drives' own master-heartbeat watchdog stops them anyway)."""
        problems = []
        if self.network is None:
            return problems
        try:
            self.command([cia402.CW_DISABLE_VOLTAGE] * self.n, [0] * self.n)
            for net in self.networks:
                net.nmt.state = "PRE-OPERATIONAL"
            for name, node in self._nodes_with_names():      # the end of a session is not a lost master
                node.sdo[cia402.CONSUMER_HEARTBEAT][1].raw = 0
        except Exception as e:
            problems.append(f"could not disable the drives on close: {e!r}")
        try:
            self.stop_sync()
            for task in [self._heartbeat_task, *self._more_heartbeats]:
                if task is not None:
                    task.stop()
        except Exception as e:
            problems.append(f"could not stop the master heartbeat: {e!r}")
        for net in self.networks:
            try:
                net.disconnect()
            except Exception as e:
                problems.append(f"disconnect failed: {e!r}")
        self.network, self.networks = None, []
        return problems
