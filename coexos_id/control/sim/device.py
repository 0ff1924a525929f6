"""The simulated device: the emulated drives, the draw-wire module and the e-stop node on one
python-can bus -- or, for a profile with ``[bus] layout = "two"``, each drive on its channel's bus
(``bus_layout``; the draw-wire module and the e-stop node on the first) -- in front of a plant
(``plant.Plant``: the native engine; ``plant.LightPlant``: a timing load).

Timing
    The plant advances on SYNC: each SYNC latches the RPDOs received before it, samples the
    state into the TPDOs, then steps ``period / 1 ms`` times with the latched torques (CiA 301
    synchronous semantics: an RPDO of cycle k acts from SYNC k+1).  With no SYNC the plant is
    frozen; the drives' master-heartbeat watchdog runs on its own thread.  On two buses the device
    steps once per pair of SYNCs: when the SYNC of the cycle has arrived on both (each drive latches,
    samples and answers on its own bus; the plant advances once), whichever comes first.

Faults
    ``faults.FaultSpec``: the bus faults (loss, delay) by ``faults.FaultyBus`` in front of the
    device, the node faults (drive fault, EMCY, heartbeat stop, encoder spike, e-stop) here, on
    the SYNC of their time.
"""

from __future__ import annotations

import logging
import threading
import time

import can
import canopen
import numpy as np

from coexos_id.control import bus_layout, cia402
from coexos_id.control.profile import DeviceProfile
from coexos_id.control.sim.drives import (
    EMCY_OVERCURRENT,
    EMCY_RPDO_TIMEOUT,
    EMCY_TEMPERATURE,
    SimDrawWire,
    SimDrive,
    sample_all,
)
from coexos_id.control.sim.faults import MASTER_SIDE, FaultyBus, SyncClock
from coexos_id.model import names

log = logging.getLogger(__name__)


class SimDevice:
    """The whole simulated device on one python-can bus (see the module docstring)."""

    def __init__(self, profile: DeviceProfile, bus, plant, *, faults=(), seed: int = 0,
                 motor_rated_torque_nm=None, estop_period_s: float = 0.01, sync_time: bool = False):
        """``bus``: a python-can bus, or one per channel of the profile's layout (a list).
        ``plant``: a ``plant.Plant`` or ``plant.LightPlant``.  ``sync_time``: heartbeats, the
        master-heartbeat watchdog and the e-stop node run on SYNC time
        (lock-step simulation: deterministic whatever the CPU load); else on the wall clock."""
        self.profile = profile
        self.sync_time = sync_time
        self.period = profile.bus.period_s
        self.n_sub = int(round(self.period / plant.dt))
        self.metrics = getattr(plant, "metrics", False)
        if self.n_sub < 1 or abs(self.n_sub * plant.dt - self.period) > 1e-9:
            raise ValueError(f"SYNC period {self.period * 1e3:g} ms must be a multiple of the plant step "
                             f"{plant.dt * 1e3:g} ms (use sync_hz = 1000, 500, 250, ...)")
        self.plant = plant
        self.faults = [f for f in faults if f.kind not in MASTER_SIDE]
        self.clock = SyncClock(self.period)
        buses = tuple(bus) if isinstance(bus, (list, tuple)) else (bus,)
        if len(buses) != bus_layout.n_buses(profile):
            raise ValueError(f"{profile.path}: [bus] layout = {profile.bus.layout!r}: {bus_layout.n_buses(profile)} "
                             f"bus(es) needed, {len(buses)} given")
        bus_faults = [f for f in self.faults if f.kind in ("frame_loss", "delay")]
        self.buses = [FaultyBus(b, bus_faults, self.clock, seed=seed + k, count_sync=k == 0) for k, b in enumerate(buses)]
        self.bus = self.buses[0]
        self.networks = [canopen.Network(b) for b in self.buses]
        for net in self.networks:
            net.NOTIFIER_CYCLE = 0.05
        self.network = self.networks[0]
        self.drive_bus = bus_layout.joint_buses(profile)         # each drive's bus
        rated = motor_rated_torque_nm or [None] * 5
        self.drives = [SimDrive(j, i, self.networks[self.drive_bus[i]], str(profile.drive_eds),
                                motor_rated_torque_nm=rated[i], sync_time=sync_time) for i, j in enumerate(profile.joints)]
        self.draw = SimDrawWire(profile, self.network, sync_time) if profile.draw_wire is not None else None
        own = {d.node.id for d in self.drives} | ({self.draw.node.id} if self.draw is not None else set())
        for b, net in enumerate(self.networks):
            net.subscribe(cia402.NMT_COB_ID, self._guard(self._nmt_cb(b)))
            net.subscribe(cia402.SYNC_COB_ID, self._guard(self._sync_cb(b)))
            for producer in sorted(set(range(1, 128)) - own):     # any node a drive's 0x1016 may name
                net.subscribe(0x700 + producer, self._guard(self._heartbeat_cb(b)))
        self.sync_count = 0
        self._syncs = [0] * len(self.buses)                      # SYNCs seen per bus
        self._step_lock = threading.Lock()
        self._seen: dict[tuple[int, int], tuple[float, float]] = {}  # (bus, producer) -> (wall clock, SYNC time)
        self._fired: set[int] = set()
        self.injected: list[tuple[str, str | None, int]] = []    # (kind, joint, SYNC count when injected)
        self._estop_task = None
        self._estop_pressed = False
        self.estop_period_s = estop_period_s
        self.errors: list[str] = []
        self.history: dict[str, list] = {k: [] for k in ("t_s", "q", "w", "torque", "sensor", "state", "tissue",
                                                         "d", "phi_h") + (("interaction",) if self.metrics else ())}
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._watch_master, name="sim-master-watchdog", daemon=True)
        self.enabled_at: float | None = None
        self.task_started_at: float | None = None

    def _guard(self, fn):
        def cb(*a):
            try:
                fn(*a)
            except Exception as e:               # never let a callback stop the device's Notifier
                self.errors.append(f"{fn.__name__}: {e!r}")
                log.exception("simulated device callback failed")
        return cb

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        for net in self.networks:
            net.connect()
        for node in self._nodes():
            self._boot(node, power_on=True)
        if self.profile.estop is not None and not self.sync_time:
            self._estop_task = self.network.send_periodic(self.profile.estop.cob_id, [0], self.estop_period_s)
        self._watch.start()

    def stop(self) -> None:
        self._stop.set()
        if self._estop_task is not None:
            try:
                self._estop_task.stop()
            except Exception:
                pass
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        if self.draw is not None:
            self.draw.node.nmt.stop_heartbeat()
        for net in self.networks:
            try:
                net.disconnect()
            except Exception as e:
                self.errors.append(f"disconnect: {e!r}")
        self._watch.join(timeout=1.0)

    # -- callbacks -----------------------------------------------------------------------------
    def _nodes(self) -> list:
        return [d.node for d in self.drives] + ([self.draw.node] if self.draw is not None else [])

    def _boot(self, node, power_on: bool = False) -> None:
        """INITIALISATION -> PRE-OPERATIONAL with the boot-up frame (CiA 301: 0x700 + id, data 0x00).
        At power-on it bypasses the injected bus faults: the device booted before their schedule."""
        msg = can.Message(arbitration_id=0x700 + node.id, data=[0], is_extended_id=False)
        bus = node.network.bus
        (bus.inner if power_on else bus).send(msg)
        node.nmt.send_command(0x80)

    def _nmt_cb(self, b: int):
        def on_nmt(can_id, data, timestamp):
            self._on_nmt(b, data)
        return on_nmt

    def _sync_cb(self, b: int):
        def on_sync(can_id, data, timestamp):
            with self._step_lock:                 # the cycle's SYNC on every bus: one step
                self._syncs[b] += 1
                if min(self._syncs) > self.sync_count:
                    self._on_sync()
        return on_sync

    def _heartbeat_cb(self, b: int):
        def on_heartbeat(can_id, data, timestamp):
            self._on_heartbeat(b, can_id)
        return on_heartbeat

    def _on_nmt(self, b: int, data):
        """NMT on bus ``b`` (for its nodes): start adopts the PDO configuration; stop disables the
        drives; the resets restore the defaults (node: everything; communication: 0x1000-0x1FFF) and
        boot again."""
        cmd, node_id = data[0], data[1]
        if cmd == 0x01:
            self._adopt_cycle_period()
        for i, d in enumerate(self.drives):
            if node_id not in (0, d.node.id) or self.drive_bus[i] != b:
                continue
            if cmd == 0x01:
                d.on_operational()
            elif cmd == 0x02:
                d.on_nmt_stopped()
            elif cmd in (0x81, 0x82):
                d.reset_application() if cmd == 0x81 else d.reset_communication()
                d.node.nmt.stop_heartbeat()
                self._boot(d.node)                # the heartbeat restarts with 0x1017's default
        if self.draw is not None and node_id in (0, self.draw.node.id) and b == 0:
            if cmd == 0x01:
                self.draw.on_operational()
            elif cmd in (0x81, 0x82):
                self.draw.ready = False
                self._boot(self.draw.node)

    def _adopt_cycle_period(self) -> None:
        """The master writes the SYNC period to 0x1006; the plant steps period / 1 ms per SYNC."""
        try:
            us = int(self.drives[0].node.sdo[cia402.CYCLE_PERIOD].raw)
        except Exception:
            return
        if us <= 0:
            return
        n = int(round(us * 1e-6 / self.plant.dt))
        if n < 1 or abs(n * self.plant.dt - us * 1e-6) > 1e-9:
            self.errors.append(f"communication cycle period {us} us is not a multiple of the plant step")
            return
        self.period, self.n_sub = us * 1e-6, n
        self.clock.period_s = self.period

    def _on_heartbeat(self, b: int, can_id: int):
        producer = can_id - 0x700
        self._seen[(b, producer)] = (time.perf_counter(), self.clock.t_s)
        for i, d in enumerate(self.drives):
            if d.producer_id == producer and self.drive_bus[i] == b:
                d.hb_lost = False

    def _check_master(self, now: float, which: int, scale: float = 1.0) -> None:
        """Consumer heartbeat of every drive: the producer its 0x1016:1 names (monitored from its first
        heartbeat on), silent beyond the timeout -> EMCY 0x8130 and the 0x6007 reaction, in any state."""
        for i, d in enumerate(self.drives):
            seen = self._seen.get((self.drive_bus[i], d.producer_id))
            if d.consumer_timeout_ms and seen is not None and now - seen[which] > scale * d.consumer_timeout_ms * 1e-3:
                d.lost_master()

    def _watch_master(self):
        """The drives' consumer heartbeat on the wall clock.  On SYNC time the SYNC handler checks;
        this thread then only catches a master that stopped sending SYNC altogether (at 100x the
        timeout: lock-step cycles may be slow on a loaded CPU)."""
        scale = 100.0 if self.sync_time else 1.0
        while not self._stop.wait(0.002):
            self._check_master(time.perf_counter(), 0, scale)
            for d in self.drives:               # RPDO deadline also when no SYNC comes (a hung master)
                rp = d.node.rpdo[1]
                if (d.rpdo_timer_ms and d.rpdo_age_s is not None and rp.timestamp and d.node.nmt.state == "OPERATIONAL"
                        and time.time() - rp.timestamp > scale * d.rpdo_timer_ms * 1e-3):
                    d.lost_master(EMCY_RPDO_TIMEOUT)

    def _inject(self, t: float) -> None:
        for k, f in enumerate(self.faults):
            if f.kind in ("frame_loss", "delay") or t < f.t_s or k in self._fired:
                if f.kind == "drive_fault" and k in self._fired and f.duration_s is not None and t >= f.t_s + f.duration_s:
                    self._drive(f.joint).fault_cause = False
                continue
            self._fired.add(k)
            self.injected.append((f.kind, f.joint, self.sync_count))
            if f.kind == "drive_fault":            # drive_fault@T:R2=0: statusword only, no EMCY
                d = self._drive(f.joint)
                d.fault_cause = True
                d.fault(EMCY_OVERCURRENT, emcy=f.value != 0)
            elif f.kind == "emcy":
                self._drive(f.joint).node.emcy.send(int(f.value) if f.value else EMCY_TEMPERATURE, 0x08)
            elif f.kind == "quick_stop":           # the drive stops on its own (a local input): no EMCY, no fault bit
                self._drive(f.joint).apply_controlword(cia402.CW_QUICK_STOP)
            elif f.kind == "heartbeat_stop":
                d = self._drive(f.joint)
                d.node.nmt.stop_heartbeat()
            elif f.kind == "encoder_spike":
                self._drive(f.joint).spike_rad = f.value if f.value is not None else 0.2
            elif f.kind == "estop":
                if self._estop_task is not None:
                    self._estop_task.update([1])
                self._estop_pressed = True

    def _sync_time_services(self, t: float) -> None:
        """Heartbeats, the e-stop node and the master watchdog on SYNC time."""
        for node in self._nodes():
            nmt = node.nmt
            if nmt.period_ms and not nmt.silent:
                every = max(1, int(round(nmt.period_ms * 1e-3 / self.period)))
                if self.sync_count % every == 0:
                    node.network.send_message(0x700 + node.id, bytes([nmt._state]))
        if self.profile.estop is not None:
            every = max(1, int(round(self.estop_period_s / self.period)))
            if self.sync_count % every == 0:
                self.network.send_message(self.profile.estop.cob_id, bytes([1 if self._estop_pressed else 0]))
        self._check_master(t, 1)

    def _drive(self, joint: str) -> SimDrive:
        return self.drives[names.ACTIVE_JOINTS.index(joint)]

    def _on_sync(self):
        self.sync_count += 1
        t = self.clock.t_s                        # bus time (SYNCs on the wire), the faults' schedule
        self._inject(t)
        if self.sync_time:
            self._sync_time_services(t)
        plant = self.plant
        for d in self.drives:
            d.latch_rpdo(self.period)
        if self.enabled_at is None and all(d.state == cia402.ENABLED for d in self.drives):
            self.enabled_at = t
        if (self.enabled_at is not None and plant.participant.start_step is None
                and t >= self.enabled_at + self.profile.safety.soft_start_s):
            plant.participant.start(plant.steps)      # the participant moves once the device's soft start is done
            self.task_started_at = t
        q, w, tau_s = plant.q, plant.w, plant.sensor_reading()
        sample_all(self.drives, q, w, tau_s)
        frames = [[] for _ in self.buses]
        for i, d in enumerate(self.drives):
            frames[self.drive_bus[i]] += d.tpdo_frames(self.sync_count)
        if self.draw is not None:
            frames[0] += self.draw.tpdo_frames(plant.d_m)
        for net, bus, out in zip(self.networks, self.buses, frames):
            with net.send_lock:                   # the TPDOs in one go, then the GIL to the bus's reader
                bus.send_many([can.Message(arbitration_id=cid, data=data, is_extended_id=False) for cid, data in out])
        time.sleep(0)                             # (real time: the socketcand hub's thread sends them now)
        torque = np.array([d.torque_nm() for d in self.drives])
        plant.set_brakes([d.braked() for d in self.drives])
        plant.advance(torque, self.n_sub)
        h = self.history
        h["t_s"].append(t)
        h["q"].append(q)
        h["w"].append(w)
        h["torque"].append(torque)
        h["sensor"].append(tau_s)
        h["state"].append([d.statusword() for d in self.drives])
        h["tissue"].append(plant.tissue_force.copy())
        if self.metrics:
            h["interaction"].append(plant.interaction.copy())
        h["d"].append(plant.d_m)
        h["phi_h"].append(plant.humeral_elevation())

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-SYNC record of the plant (truth), as arrays."""
        return {k: np.asarray(v) for k, v in self.history.items()}
