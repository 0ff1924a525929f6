"""The simulated device's plants.

Plant
    The native engine (``coexos_id.physics.native``: the model's whole physics as the C plugin
    ``coexos.physics`` inside ``mj_step``) with the parameters given (the "true" device and
    participant), on a model of its own.  The drives are torque sources: the drives' position gains
    (the plugin's ``KP``/``KD``) are zero and the torque each drive applies (target torque x rated
    torque, limited by its 0x6072) goes into ``qfrc_applied`` at R1-R5, on top of the physics' drive
    friction, viscous loss, reflected rotor inertia and the R2 balance spring.  A drive that is not
    OPERATION ENABLED holds its joint with its brake, modelled as the simulation config's stiff
    position gains (written into the plugin's ``KP``/``KD`` slots) around the pose where the brake
    engaged (the plugin's reference controls).  The participant's muscle couples go into
    ``xfrc_applied`` between ``mj_step1`` and ``mj_step2`` (they see the step's own kinematics),
    their damping into this model's ``dof_damping``.

    The torque sensors (0x6077) read ``physics.forces.sensor_torque_nm`` of the drive torque
    incl. the brake and the commanded torque: the plugin's sensor gives it for its own drive torque
    (friction + brake PD, less viscous loss and rotor inertia at the step's acceleration, which
    already includes the commanded torque), so the commanded torque is added to it.  The tissue
    forces are the plugin sensor's.  Building it imports JAX (parameters, the native engine's
    model writer); the step (:meth:`Plant.advance`) is MuJoCo and NumPy only.

LightPlant
    a cheap stand-in for timing the controller: no MuJoCo step, no JAX.

The participant (``participant.Participant``) and the strapping pose live in :mod:`.participant`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from coexos_id.control.identified import numpy_tree
from coexos_id.control.sim.participant import Participant
from coexos_id.model import pose
from coexos_id.physics.forcelaws import humeral_elevation_rad, tissue_wrench
from coexos_id.model import names


class Plant:
    """Real-time native-engine plant: torque-controlled drives with brakes, a participant, sensors.

    ``p``, ``cond``: the true parameters (``model.params.Params``) and the trial's condition;
    ``spec``: the task (``experiments.protocol.TrialSpec``: the start pose, the participant's
    task); ``participant``: one of ``profile.PARTICIPANTS``.  ``metrics``: compute the tissue's
    load on the drives (:meth:`interaction_torque`, ~0.2 ms) after every :meth:`advance`.
    """

    def __init__(self, p, cond, spec, *, participant: str = "relaxed", effort: float = 1.0, side: str = "right",
                 sex: str = "male", timestep: float | None = None, torque_noise_nm: float = 0.02, seed: int = 0,
                 metrics: bool = False):
        from coexos_id.experiments import protocol
        from coexos_id.physics import forces
        from coexos_id.physics.native import engine
        cfg = forces.default_sim_config()
        self.m = m = engine.native_model(side, timestep)
        engine.write_native_params(m, p, cond, cfg, sex)
        self.dt = float(m.opt.timestep)
        self.participant = Participant(participant, m, spec, side=side, effort=effort)
        for dof, c in self.participant.joint_damping().items():
            m.dof_damping[dof] += c
        # the brakes: the plugin's position gains, a view into this model's coexos_params
        field = m.numeric(engine.PARAMS_FIELD).id
        adr = int(m.numeric_adr[field])
        lay = engine.param_layout()
        self._kp, self._kd = (m.numeric_data[adr + lay[k].start:adr + lay[k].stop] for k in ("KP", "KD"))
        self._kp_brake, self._kd_brake = np.asarray(cfg.kp_nm_per_rad, float), np.asarray(cfg.kd_nm_s_per_rad, float)
        self._torque_slice, self._tissue_slice = engine.sensor_slices(m)
        self._controls = engine.controls
        self.d = mujoco.MjData(m)
        self.side = side
        idx = lambda adr, joints: [int(adr[m.joint(j).id]) for j in joints]
        self.a_q, self.a_d = idx(m.jnt_qposadr, names.ACTIVE_JOINTS), idx(m.jnt_dofadr, names.ACTIVE_JOINTS)
        self.s_q = idx(m.jnt_qposadr, names.SLIDERS)
        self.humerus = m.body(names.HUMERUS).id
        self.cuff_sites = [(m.site(a).id, m.site(b).id) for a, b in names.CUFF_SITES]
        self.tissue = numpy_tree(p.participant.tissue)
        self.slip_smoothing, self.slip_eps = float(cfg.slip_smoothing), float(cfg.slip_direction_eps_m)
        self.strapped = np.asarray(cond.strapped, float)
        self.rng = np.random.default_rng(seed)
        self.torque_noise = torque_noise_nm
        self.metrics = metrics
        self._jac = np.zeros((4, 3, m.nv))
        self.steps = 0
        self.reset(protocol.reference(spec, self.dt)[0][0])

    def reset(self, q_start) -> None:
        """At rest in the strapping pose at ``q_start`` (5,) [rad], tissue relaxed, every brake
        engaged there; the step count and the participant's start are kept."""
        mujoco.mj_resetData(self.m, self.d)
        self.d.qpos[:] = pose.strapping_qpos(pose.strapping_source(self.m), np.asarray(q_start, float), self.side)
        mujoco.mj_kinematics(self.m, self.d)          # the pose's frames before the first step
        self.braked = np.ones(5, bool)
        self.brake_pos = self.q
        self._write_brakes()
        self.extra = np.zeros(5)
        self.sensor = np.zeros(5)
        self.tissue_force = np.zeros((2, 3))
        self.interaction = np.zeros(5)

    @property
    def q(self) -> np.ndarray:
        return self.d.qpos[self.a_q].copy()

    @property
    def w(self) -> np.ndarray:
        return self.d.qvel[self.a_d].copy()

    @property
    def d_m(self) -> np.ndarray:
        return self.d.qpos[self.s_q].copy()

    @property
    def position_gains(self) -> tuple[np.ndarray, np.ndarray]:
        """The drives' position gains (kp, kd) (5,) as the plugin reads them now: the brakes'."""
        return self._kp.copy(), self._kd.copy()

    def _write_brakes(self) -> None:
        b = self.braked.astype(float)
        self._kp[:] = self._kp_brake * b
        self._kd[:] = self._kd_brake * b
        self.d.ctrl[:] = self._controls(self.brake_pos, np.zeros(5))

    def set_brakes(self, braked) -> None:
        braked = np.asarray(braked, bool)
        newly = braked & ~self.braked
        if newly.any():
            self.brake_pos[newly] = self.q[newly]
        if not np.array_equal(braked, self.braked):
            self.braked = braked.copy()
            self._write_brakes()

    def step(self) -> None:
        """One plant step with the latched commanded torque ``self.extra`` (5,) [N*m]."""
        m, d = self.m, self.d
        mujoco.mj_step1(m, d)
        self.participant.apply(m, d, self.steps)
        d.qfrc_applied[self.a_d] = self.extra
        mujoco.mj_step2(m, d)
        self.steps += 1

    def advance(self, torque, n_steps: int) -> None:
        """``n_steps`` plant steps with ``torque`` (5,) [N*m] applied by the unbraked drives."""
        self.extra = np.where(self.braked, 0.0, np.asarray(torque, float))
        for _ in range(n_steps):
            self.step()
        s = self.d.sensordata
        self.sensor = s[self._torque_slice] + self.extra        # the commanded torque is not in the plugin's
        self.tissue_force = s[self._tissue_slice].reshape(2, 3)
        if self.metrics:
            self.interaction = self.interaction_torque()

    def humeral_elevation(self) -> float:
        """Angle of the humerus from the downward vertical [rad] (the physics' girdle's law)."""
        return float(humeral_elevation_rad(self.d.xmat[self.humerus].reshape(3, 3)))

    def sensor_reading(self) -> np.ndarray:
        return self.sensor + self.torque_noise * self.rng.standard_normal(5)

    def interaction_torque(self) -> np.ndarray:
        """Generalized force of the tissue on the exoskeleton's R1-R5 [N*m] at the current state
        (the plugin's tissue state): what the arm loads each drive with."""
        m, d = self.m, self.d
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        n = len(self.tissue.hysteresis_n_per_m[0])
        state = d.plugin_state[int(m.plugin_stateadr[0]):]
        out = np.zeros(m.nv)
        for c, (exo, arm) in enumerate(self.cuff_sites):
            if self.strapped[c] < 0.5:
                continue
            jpe, jre, jpa, jra = self._jac
            mujoco.mj_jacSite(m, d, jpe, jre, exo)
            mujoco.mj_jacSite(m, d, jpa, jra, arm)
            f, t, *_ = tissue_wrench(d.site_xpos[exo], d.site_xmat[exo].reshape(3, 3), d.site_xpos[arm],
                                     d.site_xmat[arm].reshape(3, 3), (jpa - jpe) @ d.qvel, (jra - jre) @ d.qvel,
                                     state[n * c:n * (c + 1)], float(state[2 * n + c]), self.tissue, c,
                                     self.slip_smoothing, self.slip_eps)
            out -= jpe.T @ f + jre.T @ t
        return out[self.a_d]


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
        self.dt = dt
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
        dt = self.dt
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
