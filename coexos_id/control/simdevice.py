"""The simulated device: five emulated CiA 402 drives (and the draw-wire module, and the e-stop
node) on a python-can bus, in front of the C-MuJoCo plant of exoskeleton + arm.

Plant
    ``coexos_id.physics.reference.ReferenceSimulator`` with the parameters given (the "true" device and
    participant).  The drives are torque sources: the simulation config's position gains are zero
    and ``extra_torque`` is the torque each drive applies (target torque x rated torque, limited by
    its 0x6072), on top of the physics' drive friction, viscous loss, reflected rotor inertia and
    the R2 balance spring.  A drive that is not OPERATION ENABLED holds its joint with its brake,
    modelled as the config's stiff position gains around the pose where the brake engaged.  The
    torque sensors (0x6077) read ``physics.sensor_torque_nm`` of the drive torque incl. the brake.

Timing
    The plant advances on SYNC: each SYNC latches the RPDOs received before it, samples the
    state into the TPDOs, then steps ``period / 1 ms`` times with the latched torques (CiA 301
    synchronous semantics: an RPDO of cycle k acts from SYNC k+1).  With no SYNC the plant is
    frozen; the drives' master-heartbeat watchdog runs on its own thread.

Participant
    ``relaxed`` (no muscle torque: the device carries the arm) or ``active``: shoulder and elbow
    muscles (pure couples on the humerus/forearm, MuJoCo ``xfrc_applied``) compensate ``effort``
    of the arm's own weight and track the task's humeral orientation with a PD, starting when
    every drive is enabled -- the healthy volunteer of the paper moving with the device.
    ``active`` holds all three axes of the humeral orientation equally stiffly; ``adapting`` is the
    same volunteer who, as the paper's did (§5: "participants adjusted their posture to fit and
    reduce constraint forces"), holds only the task's elevation stiffly and yields to the device in
    the other two axes (plane of elevation and axial rotation, ``k_off_task_nm_per_rad``).

Faults (``FaultSpec``, ``--fault KIND@T[:ARG][/DURATION]``, T in seconds of SYNC time)
    ``frame_loss@T:P`` drop each frame the device sends or receives with probability P;
    ``delay@T:S`` delay the device's frames by S seconds; ``drive_fault@T:R2`` CiA 402 fault +
    EMCY 0x2310; ``emcy@T:R2`` an EMCY alone (``drive_fault@T:R2=0``: the fault without EMCY); ``heartbeat_stop@T:R4``; ``encoder_spike@T:R2[=RAD]``
    one position sample off by RAD (0.2); ``bus_off@T`` (master side) sends fail and a bus-off
    error frame arrives; ``estop@T`` the e-stop node reports pressed.  python-can's virtual
    interface never loses or delays frames, so all of this is done in :class:`FaultyBus`.
"""

from __future__ import annotations

import copy
import dataclasses
import heapq
import logging
import math
import random
import socket
import threading
import time

import can
import canopen
import mujoco
import numpy as np

from coexos_id.control import cia402
from coexos_id.control.compensation import TissueArrays, _np_tree
from coexos_id.control.profile import PARTICIPANTS, DeviceProfile
from coexos_id.model import names
from coexos_id.physics.forcelaws import tissue_wrench

log = logging.getLogger(__name__)

FAULT_KINDS = ("frame_loss", "delay", "drive_fault", "emcy", "heartbeat_stop", "encoder_spike", "bus_off", "estop")
MASTER_SIDE = ("bus_off",)
EMCY_OVERCURRENT, EMCY_TEMPERATURE, EMCY_HEARTBEAT, EMCY_PARAMETER = 0x2310, 0x4310, 0x8130, 0x6320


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
        if kind in ("drive_fault", "emcy", "heartbeat_stop", "encoder_spike"):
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

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._active("bus_off") is not None:
            raise can.CanOperationError("bus off (injected): the CAN controller refuses to transmit")
        if self.count_sync and msg.arbitration_id == cia402.SYNC_COB_ID:
            self.clock.count += 1
        if self._lose():
            return
        f = self._active("delay")
        if f is not None:
            self.delayed += 1
            self._schedule(time.perf_counter() + f.value, copy.copy(msg))
            return
        self.inner.send(msg, timeout)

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


# ---------------------------------------------------------------------------
# Plant

class Participant:
    """Muscle couples of the participant's arm (none for ``relaxed``)."""

    def __init__(self, kind: str, sim, spec, *, effort: float = 1.0, k_shoulder_nm_per_rad: float = 100.0,
                 d_shoulder_nm_s_per_rad: float = 10.0, k_elbow_nm_per_rad: float = 30.0,
                 d_elbow_nm_s_per_rad: float = 3.0, k_off_task_nm_per_rad: float = 10.0):
        if kind not in PARTICIPANTS:
            raise ValueError(f"participant must be one of {PARTICIPANTS}, got {kind!r}")
        self.kind, self.effort = kind, float(effort)
        self.k_s, self.d_s, self.k_e, self.d_e = k_shoulder_nm_per_rad, d_shoulder_nm_s_per_rad, k_elbow_nm_per_rad, d_elbow_nm_s_per_rad
        self.k_off = k_shoulder_nm_per_rad if kind == "active" else k_off_task_nm_per_rad
        self.start_step: int | None = None
        if kind == "relaxed":
            return
        import jax

        from coexos_id.experiments import protocol
        q_ref, _, _ = protocol.reference(spec, sim.dt)
        qpos = np.asarray(jax.vmap(sim.initial_qpos)(q_ref))
        quat = qpos[:, sim.idx.shoulder_qpos:sim.idx.shoulder_qpos + 4]
        self.R_des = np.empty((len(quat), 9))
        for k, qk in enumerate(quat):
            mujoco.mju_quat2Mat(self.R_des[k], qk)
        self.R_des = self.R_des.reshape(-1, 3, 3)
        # the task's elevation axis: normal to the plane swept by the humerus's long axis (body z)
        axes = self.R_des[:, :, 2]
        far = int(np.argmax(np.arccos(np.clip(axes @ axes[0], -1.0, 1.0))))
        n = np.cross(axes[0], axes[far])
        self.task_axis = n / np.linalg.norm(n) if np.linalg.norm(n) > 1e-9 else np.zeros(3)
        self.elbow_ref = q_ref[:, 3]
        m = sim.mj
        self.b_hum, self.b_fa, self.b_hand = (m.body(n).id for n in (names.HUMERUS, names.FOREARM, names.HAND))
        self.j_el, self.j_pr = m.joint(names.ELBOW).id, m.joint(names.PRONATION).id
        self.q_el, self.v_el = int(m.jnt_qposadr[self.j_el]), int(m.jnt_dofadr[self.j_el])
        self.q_pr, self.v_pr = int(m.jnt_qposadr[self.j_pr]), int(m.jnt_dofadr[self.j_pr])
        self._vel = np.zeros(6)

    def joint_damping(self, sim) -> dict[int, float]:
        """The muscles' damping as joint damping {dof: N*m*s/rad} -- integrated implicitly by MuJoCo
        (an explicit couple would be unstable about the humerus's long axis at 1 ms)."""
        if self.kind == "relaxed":
            return {}
        m = sim.mj
        sh = int(m.jnt_dofadr[m.joint(names.SHOULDER).id])
        out = {sh + i: self.effort * self.d_s for i in range(3)}
        out[self.v_el] = self.effort * self.d_e
        out[self.v_pr] = self.effort * 0.3 * self.d_e
        return out

    def start(self, step: int) -> None:
        if self.start_step is None:
            self.start_step = step

    def apply(self, m, d, step: int) -> None:
        if self.kind == "relaxed":
            return
        k = 0 if self.start_step is None else min(step - self.start_step, len(self.R_des) - 1)
        g = m.opt.gravity
        bodies = (self.b_hum, self.b_fa, self.b_hand)
        gh = d.xpos[self.b_hum]
        tau_g = -sum(np.cross(d.xipos[b] - gh, m.body_mass[b] * g) for b in bodies)
        R_h = d.xmat[self.b_hum].reshape(3, 3)
        E = self.R_des[k] @ R_h.T
        err = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, self.b_hum, self._vel, 0)
        on_task = (err @ self.task_axis) * self.task_axis
        tau_s = self.effort * (tau_g + self.k_s * on_task + self.k_off * (err - on_task))
        # elbow: about the hinge only (the rest is carried by the joint)
        elbow = d.xpos[self.b_fa]
        axis_e = d.xmat[self.b_fa].reshape(3, 3) @ m.jnt_axis[self.j_el]
        grav_e = -sum(np.cross(d.xipos[b] - elbow, m.body_mass[b] * g) for b in (self.b_fa, self.b_hand))
        t_e = self.effort * (grav_e @ axis_e + self.k_e * (self.elbow_ref[k] - d.qpos[self.q_el]))
        axis_p = d.xmat[self.b_fa].reshape(3, 3) @ m.jnt_axis[self.j_pr]
        t_p = -self.effort * self.k_e * 0.3 * d.qpos[self.q_pr]
        pair = t_e * axis_e + t_p * axis_p
        d.xfrc_applied[self.b_hum, 3:] = tau_s - pair
        d.xfrc_applied[self.b_fa, 3:] = pair


class Plant:
    """Real-time C-MuJoCo plant: torque-controlled drives with brakes, a participant, sensors."""

    def __init__(self, sim, p, cond, spec, *, participant: Participant, torque_noise_nm: float = 0.02,
                 seed: int = 0, metrics: bool = True):
        import dataclasses as dc

        import jax.numpy as jnp

        from coexos_id.physics import forces as physics
        from coexos_id.physics.reference import ReferenceSimulator
        self.sim, self.p = sim, p
        cfg = physics.default_sim_config()
        self._kp, self._kd = np.asarray(cfg.kp_nm_per_rad), np.asarray(cfg.kd_nm_s_per_rad)
        self._jnp, self._replace = jnp, dc.replace
        self.cfg0 = cfg
        import jax
        cond = jax.tree.map(jnp.asarray, cond)     # device arrays once: fewer transfers per jitted step
        self.ref = ReferenceSimulator(sim, p, cond, dc.replace(cfg, kp_nm_per_rad=jnp.zeros(5), kd_nm_s_per_rad=jnp.zeros(5)))
        from coexos_id.experiments import protocol
        q0, _, _ = protocol.reference(spec, sim.dt)
        self.ref.reset(q0[0])
        # compile the jitted force function now, not in the first SYNC (it takes seconds)
        mujoco.mj_fwdPosition(self.ref.m, self.ref.d)
        self.ref._forces(self.ref.snapshot(), self.ref.state, self.ref.p, self.ref.cond, q0[0], np.zeros(5), self.ref.cfg)
        self.drives = _np_tree(p.device.drives)
        self.tissue = TissueArrays(**{f.name: np.asarray(getattr(p.participant.tissue, f.name))
                                      for f in dataclasses.fields(p.participant.tissue)})
        self.slip_smoothing, self.slip_eps = float(cfg.slip_smoothing), float(cfg.slip_direction_eps_m)
        self.sensor_torque_nm = physics.sensor_torque_nm
        self.participant = participant
        for dof, c in participant.joint_damping(sim).items():
            self.ref.base_damping[dof] += c
        self.a_q, self.a_d = list(sim.idx.active_qpos), list(sim.idx.active_dof)
        self.s_q = list(sim.idx.slider_qpos)
        self.strapped = np.asarray(cond.strapped, float)
        self.braked = np.ones(5, bool)
        self.brake_pos = self.q.copy()
        self._apply_brakes()
        self.sensor = np.zeros(5)
        self.rng = np.random.default_rng(seed)
        self.torque_noise = torque_noise_nm
        self.steps = 0
        self.metrics = metrics
        self.tissue_force = np.zeros((2, 3))
        self.interaction = np.zeros(5)

    @property
    def q(self) -> np.ndarray:
        return self.ref.d.qpos[self.a_q].copy()

    @property
    def w(self) -> np.ndarray:
        return self.ref.d.qvel[self.a_d].copy()

    @property
    def d_m(self) -> np.ndarray:
        return self.ref.d.qpos[self.s_q].copy()

    def _apply_brakes(self) -> None:
        b = self.braked.astype(float)
        self.ref.cfg = self._replace(self.ref.cfg, kp_nm_per_rad=self._jnp.asarray(self._kp * b),
                                     kd_nm_s_per_rad=self._jnp.asarray(self._kd * b))

    def set_brakes(self, braked) -> None:
        braked = np.asarray(braked, bool)
        newly = braked & ~self.braked
        if newly.any():
            self.brake_pos[newly] = self.q[newly]
        if not np.array_equal(braked, self.braked):
            self.braked = braked.copy()
            self._apply_brakes()

    def advance(self, torque, n_steps: int) -> None:
        """``n_steps`` plant steps with ``torque`` (5,) [N*m] applied by the unbraked drives."""
        extra = np.where(self.braked, 0.0, np.asarray(torque, float))
        m, d = self.ref.m, self.ref.d
        for _ in range(n_steps):
            self.participant.apply(m, d, self.steps)
            v0 = d.qvel[self.a_d].copy()
            f = self.ref.step(self.brake_pos, np.zeros(5), extra)
            acc = (d.qvel[self.a_d] - v0) / self.sim.dt
            self.sensor = np.asarray(self.sensor_torque_nm(f.drive_torque_nm + extra, v0, acc, self.drives))
            self.tissue_force = f.tissue_force_n
            self.steps += 1
        if self.metrics:
            self.interaction = self.interaction_torque()

    def humeral_elevation(self) -> float:
        """Angle of the humerus from the downward vertical [rad] (as the physics' girdle sees it)."""
        R = self.ref.d.xmat[self.sim.idx.humerus_body].reshape(3, 3)
        return math.atan2(math.hypot(R[0, 2], R[1, 2]), R[2, 2])

    def sensor_reading(self) -> np.ndarray:
        return self.sensor + self.torque_noise * self.rng.standard_normal(5)

    def interaction_torque(self) -> np.ndarray:
        """Generalized force of the tissue on the exoskeleton's R1-R5 [N*m]: what the arm loads each drive with."""
        m, d = self.ref.m, self.ref.d
        mujoco.mj_fwdPosition(m, d)
        snap = self.ref.snapshot()
        st = self.ref.state
        q = np.zeros(m.nv)
        for c in range(2):
            if self.strapped[c] < 0.5:
                continue
            v_rel = snap.qvel @ (snap.jacp_arm[c] - snap.jacp_exo[c])
            w_rel = snap.qvel @ (snap.jacr_arm[c] - snap.jacr_exo[c])
            f, t, *_ = tissue_wrench(snap.exo_pos[c], snap.exo_rot[c], snap.arm_pos[c], snap.arm_rot[c], v_rel, w_rel,
                                     np.asarray(st.slip_m[c]), float(st.axial_prev_m[c]), self.tissue, c,
                                     self.slip_smoothing, self.slip_eps)
            q -= snap.jacp_exo[c] @ f + snap.jacr_exo[c] @ t
        return q[self.a_d]


class _Idle:
    """A participant that does nothing (for the light plant)."""
    start_step = None

    def start(self, step):
        self.start_step = step


class LightPlant:
    """A cheap stand-in plant for timing the controller: per joint ``I q'' = tau - g(q) - b q'``
    with the exoskeleton's reflected inertia, a gravity-like load and viscous friction, braked like
    the real plant.  No MuJoCo, no JAX: it keeps up at 1 kHz in a process of its own, so what a
    benchmark measures is the controller, not the plant."""

    def __init__(self, q0, *, dt: float = 1e-3, seed: int = 0):
        self.sim = type("SimInfo", (), {"dt": dt})()
        # heavy and well damped: whatever the loop's latency, it stays calm (it is a timing load, not physics)
        self.inertia = np.array([6.0, 10.0, 4.0, 2.0, 3.0])
        self.load = np.array([0.0, 8.0, 0.0, 2.0, 0.0])
        self.b = np.array([40.0, 60.0, 20.0, 10.0, 10.0])
        self._q = np.asarray(q0, float).copy()
        self._w = np.zeros(5)
        self.braked = np.ones(5, bool)
        self.brake_pos = self._q.copy()
        self.sensor = np.zeros(5)
        self.participant = _Idle()
        self.rng = np.random.default_rng(seed)
        self.steps = 0
        self.tissue_force = np.zeros((2, 3))
        self.interaction = np.zeros(5)

    q = property(lambda self: self._q.copy())
    w = property(lambda self: self._w.copy())
    d_m = property(lambda self: np.zeros(4))

    def humeral_elevation(self) -> float:
        return float(self._q[1])

    def set_brakes(self, braked) -> None:
        braked = np.asarray(braked, bool)
        self.brake_pos = np.where(braked & ~self.braked, self._q, self.brake_pos)
        self.braked = braked.copy()

    def advance(self, torque, n_steps: int) -> None:
        dt = self.sim.dt
        for _ in range(n_steps):
            tau = np.where(self.braked, 3000.0 * (self.brake_pos - self._q) - 150.0 * self._w, torque)
            grav = self.load * np.sin(self._q)
            acc = (tau - grav - self.b * self._w) / self.inertia
            self._w = self._w + dt * acc
            self._q = self._q + dt * self._w
            self.sensor = tau - self.b * self._w
            self.steps += 1

    def sensor_reading(self) -> np.ndarray:
        return self.sensor + 0.02 * self.rng.standard_normal(5)


# ---------------------------------------------------------------------------
# Emulated nodes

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

    def sample(self, q, w, tau_sensor) -> None:
        j = self.joint
        self.position = int(cia402.rad_to_counts(q + self.spike_rad, j.encoder_counts_per_rev, j.direction, j.zero_offset_counts))
        self.velocity = int(cia402.rad_s_to_counts_s(w, j.encoder_counts_per_rev, j.direction))
        self.torque_pm = int(cia402.torque_to_permille(tau_sensor, self.rated_nm))
        self.spike_rad = 0.0

    def transmit(self, network) -> None:
        if self.silent or not self.ready or self.node.nmt.state != "OPERATIONAL":
            return
        network.send_message(0x180 + self.node.id, cia402.TPDO1.pack(self.statusword(), self.torque_pm))
        network.send_message(0x280 + self.node.id, cia402.TPDO2.pack(self.position, self.velocity))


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

    def transmit(self, network, d_m) -> None:
        if not self.ready or self.node.nmt.state != "OPERATIONAL":
            return
        counts = np.clip(np.rint(np.asarray(d_m[:3]) / self.dw.m_per_count), -32768, 32767).astype(int)
        network.send_message(0x180 + self.node.id, cia402.DRAW_WIRE.pack(*counts))


class SimDevice:
    """The whole simulated device on one python-can bus (see the module docstring)."""

    def __init__(self, profile: DeviceProfile, bus: can.BusABC, plant: Plant, *, faults=(), seed: int = 0,
                 motor_rated_torque_nm=None, estop_period_s: float = 0.01, sync_time: bool = False):
        """``sync_time``: heartbeats, the master-heartbeat watchdog and the e-stop node run on SYNC time
        (lock-step simulation: deterministic whatever the CPU load); else on the wall clock."""
        self.profile = profile
        self.sync_time = sync_time
        self.period = profile.bus.period_s
        self.n_sub = int(round(self.period / plant.sim.dt))
        self.metrics = getattr(plant, "metrics", False)
        if self.n_sub < 1 or abs(self.n_sub * plant.sim.dt - self.period) > 1e-9:
            raise ValueError(f"SYNC period {self.period * 1e3:g} ms must be a multiple of the plant step "
                             f"{plant.sim.dt * 1e3:g} ms (use sync_hz = 1000, 500, 250, ...)")
        self.plant = plant
        self.faults = [f for f in faults if f.kind not in MASTER_SIDE]
        self.clock = SyncClock(self.period)
        self.bus = FaultyBus(bus, [f for f in self.faults if f.kind in ("frame_loss", "delay")], self.clock, seed=seed,
                             count_sync=True)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = 0.05
        rated = motor_rated_torque_nm or [None] * 5
        self.drives = [SimDrive(j, i, self.network, str(profile.drive_eds), motor_rated_torque_nm=rated[i],
                                sync_time=sync_time) for i, j in enumerate(profile.joints)]
        self.draw = SimDrawWire(profile, self.network, sync_time) if profile.draw_wire is not None else None
        self.network.subscribe(cia402.NMT_COB_ID, self._guard(self._on_nmt))
        self.network.subscribe(cia402.SYNC_COB_ID, self._guard(self._on_sync))
        self.network.subscribe(0x700 + profile.bus.master_node_id, self._guard(self._on_master_heartbeat))
        self.sync_count = 0
        self._master_seen: float | None = None
        self._master_seen_sync: float | None = None
        self._fired: set[int] = set()
        self.injected: list[tuple[str, str | None, int]] = []    # (kind, joint, SYNC count when injected)
        self._estop_task = None
        self._estop_pressed = False
        self.estop_period_s = estop_period_s
        self.errors: list[str] = []
        self.history: dict[str, list] = {k: [] for k in ("t_s", "q", "w", "torque", "sensor", "state", "tissue",
                                                         "interaction", "d", "phi_h")}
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
        self.network.connect()
        for d in self.drives:
            d.node.nmt.send_command(0x80)        # boot -> PRE-OPERATIONAL
        if self.draw is not None:
            self.draw.node.nmt.send_command(0x80)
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
        try:
            self.network.disconnect()
        except Exception as e:
            self.errors.append(f"disconnect: {e!r}")
        self._watch.join(timeout=1.0)

    # -- callbacks -----------------------------------------------------------------------------
    def _on_nmt(self, can_id, data, timestamp):
        cmd, node_id = data[0], data[1]
        if cmd != 0x01:
            return
        self._adopt_cycle_period()
        for d in self.drives:
            if node_id in (0, d.node.id):
                d.on_operational()
        if self.draw is not None and node_id in (0, self.draw.node.id):
            self.draw.on_operational()

    def _adopt_cycle_period(self) -> None:
        """The master writes the SYNC period to 0x1006; the plant steps period / 1 ms per SYNC."""
        try:
            us = int(self.drives[0].node.sdo[cia402.CYCLE_PERIOD].raw)
        except Exception:
            return
        if us <= 0:
            return
        n = int(round(us * 1e-6 / self.plant.sim.dt))
        if n < 1 or abs(n * self.plant.sim.dt - us * 1e-6) > 1e-9:
            self.errors.append(f"communication cycle period {us} us is not a multiple of the plant step")
            return
        self.period, self.n_sub = us * 1e-6, n
        self.clock.period_s = self.period

    def _on_master_heartbeat(self, can_id, data, timestamp):
        self._master_seen = time.perf_counter()
        self._master_seen_sync = self.clock.t_s

    def _check_master(self, age_s: float, scale: float = 1.0) -> None:
        for d in self.drives:
            try:
                raw = d.node.sdo[cia402.CONSUMER_HEARTBEAT][1].raw
            except Exception:
                continue
            timeout_ms = raw & 0xFFFF
            if timeout_ms and age_s > scale * timeout_ms * 1e-3 and d.state not in (
                    cia402.FAULT, cia402.SWITCH_ON_DISABLED):
                d.fault(EMCY_HEARTBEAT)

    def _watch_master(self):
        """Consumer heartbeat (0x1016) of every drive: a silent master means quick stop -> fault.
        On SYNC time the SYNC handler checks; this thread then only catches a master that stopped
        sending SYNC altogether (at 100x the timeout: lock-step cycles may be slow on a loaded CPU)."""
        while not self._stop.wait(0.002):
            seen = self._master_seen
            if seen is not None:
                self._check_master(time.perf_counter() - seen, 100.0 if self.sync_time else 1.0)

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
        nodes = [d.node for d in self.drives] + ([self.draw.node] if self.draw is not None else [])
        for node in nodes:
            nmt = node.nmt
            if nmt.period_ms and not nmt.silent:
                every = max(1, int(round(nmt.period_ms * 1e-3 / self.period)))
                if self.sync_count % every == 0:
                    self.network.send_message(0x700 + node.id, bytes([nmt._state]))
        if self.profile.estop is not None:
            every = max(1, int(round(self.estop_period_s / self.period)))
            if self.sync_count % every == 0:
                self.network.send_message(self.profile.estop.cob_id, bytes([1 if self._estop_pressed else 0]))
        if self._master_seen_sync is not None:
            self._check_master(t - self._master_seen_sync)

    def _drive(self, joint: str) -> SimDrive:
        return self.drives[names.ACTIVE_JOINTS.index(joint)]

    def _on_sync(self, can_id, data, timestamp):
        self.sync_count += 1
        t = self.clock.t_s                        # bus time (SYNCs on the wire), the faults' schedule
        self._inject(t)
        if self.sync_time:
            self._sync_time_services(t)
        plant = self.plant
        for d in self.drives:
            d.latch_rpdo()
        if self.enabled_at is None and all(d.state == cia402.ENABLED for d in self.drives):
            self.enabled_at = t
        if (self.enabled_at is not None and plant.participant.start_step is None
                and t >= self.enabled_at + self.profile.safety.soft_start_s):
            plant.participant.start(plant.steps)      # the participant moves once the device's soft start is done
            self.task_started_at = t
        q, w, tau_s = plant.q, plant.w, plant.sensor_reading()
        for i, d in enumerate(self.drives):
            d.sample(q[i], w[i], tau_s[i])
            d.transmit(self.network)
        if self.draw is not None:
            self.draw.transmit(self.network, plant.d_m)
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
        h["interaction"].append(plant.interaction.copy())
        h["d"].append(plant.d_m)
        h["phi_h"].append(plant.humeral_elevation())

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-SYNC record of the plant (truth), as arrays."""
        return {k: np.asarray(v) for k, v in self.history.items()}


# ---------------------------------------------------------------------------
# socketcand protocol server: share a virtual bus with other processes over loopback TCP

class SocketcandHub:
    """A minimal socketcand (rawmode) server on 127.0.0.1 bridging clients to a virtual channel.

    The controller in another process connects with python-can's own ``socketcand`` interface
    (``interface="socketcand", host="127.0.0.1", port=PORT, channel=CHANNEL``).  Loopback only:
    it never listens on another address.
    """

    def __init__(self, channel: str, port: int = 29536, host: str = "127.0.0.1"):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the simulated bus listens on the loopback interface only")
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.server = socket.create_server((host, port))
        self.port = self.server.getsockname()[1]
        self.clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True, name="socketcand-accept"),
                         threading.Thread(target=self._from_bus, daemon=True, name="socketcand-bus")]
        for t in self._threads:
            t.start()

    def _accept(self):
        self.server.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True, name="socketcand-client").start()

    def _client(self, conn: socket.socket):
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            conn.sendall(b"< hi >")
            buf = b""
            opened = False
            while not self._stop.is_set():
                chunk = conn.recv(4096)
                if not chunk:
                    break
                buf += chunk
                while b">" in buf:
                    raw, buf = buf.split(b">", 1)
                    cmd = raw.decode("ascii", "replace").strip().lstrip("<").strip()
                    if cmd.startswith("open"):
                        conn.sendall(b"< ok >")
                        opened = True
                    elif cmd == "rawmode":
                        conn.sendall(b"< ok >")
                        # python-can's client reads its "< ok >" with one recv(); let it, before frames flow
                        time.sleep(0.05)
                        with self._lock:
                            self.clients.append(conn)
                    elif cmd.startswith("send") and opened:
                        parts = cmd.split()
                        can_id, n = int(parts[1], 16), int(parts[2], 16)
                        data = bytes(int(x, 16) for x in parts[3:3 + n])
                        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=len(parts[1]) > 3)
                        self.bus.send(msg)
                        self._broadcast(msg, exclude=conn)
        except OSError:
            pass
        finally:
            with self._lock:
                if conn in self.clients:
                    self.clients.remove(conn)
            conn.close()

    def _broadcast(self, msg: can.Message, exclude=None):
        ts = time.time()
        cid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        line = f"< frame {cid} {ts:.6f} {bytes(msg.data).hex().upper()} >".encode()
        with self._lock:
            clients = [c for c in self.clients if c is not exclude]
        for c in clients:
            try:
                c.sendall(line)
            except OSError:
                pass

    def _from_bus(self):
        while not self._stop.is_set():
            msg = self.bus.recv(0.1)
            if msg is not None and not msg.is_error_frame:
                self._broadcast(msg)

    def close(self):
        self._stop.set()
        self.server.close()
        with self._lock:
            for c in self.clients:
                try:
                    c.close()
                except OSError:
                    pass
        for t in self._threads:
            t.join(timeout=1.0)
        self.bus.shutdown()
