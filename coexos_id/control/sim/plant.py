"""The simulated device's plants and its participant.

Plant
    ``coexos_id.physics.reference.ReferenceSimulator`` with the parameters given (the "true" device and
    participant).  The drives are torque sources: the simulation config's position gains are zero
    and ``extra_torque`` is the torque each drive applies (target torque x rated torque, limited by
    its 0x6072), on top of the physics' drive friction, viscous loss, reflected rotor inertia and
    the R2 balance spring.  A drive that is not OPERATION ENABLED holds its joint with its brake,
    modelled as the config's stiff position gains around the pose where the brake engaged.  The
    torque sensors (0x6077) read ``physics.sensor_torque_nm`` of the drive torque incl. the brake.
    Building it imports JAX (the reference step's forces are jitted); this module does not.

LightPlant
    a cheap stand-in for timing the controller: no MuJoCo step, no JAX.

Participant
    ``relaxed`` (no muscle torque: the device carries the arm) or ``active``: shoulder and elbow
    muscles (pure couples on the humerus/forearm, MuJoCo ``xfrc_applied``) compensate ``effort``
    of the arm's own weight and track the task's humeral orientation with a PD, starting when
    every drive is enabled -- the healthy volunteer of the paper moving with the device.
    ``active`` holds all three axes of the humeral orientation equally stiffly; ``adapting`` is the
    same volunteer who, as the paper's did (§5: "participants adjusted their posture to fit and
    reduce constraint forces"), holds only the task's elevation stiffly and yields to the device in
    the other two axes (plane of elevation and axial rotation, ``k_off_task_nm_per_rad``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from coexos_id.control.identified import numpy_tree
from coexos_id.control.profile import PARTICIPANTS
from coexos_id.model import names
from coexos_id.physics.forcelaws import humeral_elevation_rad, tissue_wrench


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
        self.ref.compile_forces(q0[0], np.zeros(5))   # now, not in the first SYNC (it takes seconds)
        self.drives = numpy_tree(p.device.drives)
        self.tissue = numpy_tree(p.participant.tissue)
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
        """Angle of the humerus from the downward vertical [rad] (the physics' girdle's law)."""
        return float(humeral_elevation_rad(self.ref.d.xmat[self.sim.idx.humerus_body].reshape(3, 3)))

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
