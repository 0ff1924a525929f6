"""Differentiable MJX simulation of a trial: the active joints follow a reference, the rest moves.

One simulation step (:func:`Simulator.step`)::

    fwd_position -> Snapshot -> physics.generalized_forces -> (dof_damping, qfrc_applied)
    -> fwd_velocity -> fwd_actuation -> fwd_acceleration -> Euler (damping implicit)

which is MuJoCo's ``mj_step1``/``mj_step2`` split with our forces in between;
``native/`` runs the same split in C MuJoCo (the plugin's passive stage).  There is no constraint
solver in the step (the model has no equalities, limits or contacts), so
forward- and reverse-mode AD both work.

A rollout is a ``lax.scan`` over log samples (each ``substeps`` simulation
steps, checkpointed for reverse mode) and is pure in ``(params, condition,
q_ref, qd_ref, config)``: ``jax.vmap`` it over parameter sets or trials.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from coexos_id.model import build as model_lib
from coexos_id.model import names, pose
from coexos_id.model.params import HYSTERESIS_THRESHOLDS_M, Params
from coexos_id.physics.forces import (
    Condition,
    Layout,
    SimConfig,
    Snapshot,
    StepForces,
    TissueState,
    generalized_forces,
    initial_tissue_state,
    sensor_torque_nm,
)
from coexos_id.pytree import frozen_pytree


@frozen_pytree
class Trajectory:
    """Logged samples of a rollout (SI): one row per log sample, at the start of its interval."""
    time_s: jax.Array              # (T,)
    qpos: jax.Array                # (T, nq)
    qvel: jax.Array                # (T, nv)
    q_ref: jax.Array               # (T, 5)
    torque_sensor_nm: jax.Array    # (T, 5) output-side torque sensors of R1-R5
    tissue_force_n: jax.Array      # (T, 2, 3) tissue force on the arm per cuff, cuff frame (radial x, y; axial z)


def _ancestor_dofs(m: mujoco.MjModel) -> list[np.ndarray]:
    """Per body, the indices of the dofs that move it (those of the body and its ancestors)."""
    out = []
    for b in range(m.nbody):
        chain = set()
        while b > 0:
            chain.add(b)
            b = int(m.body_parentid[b])
        out.append(np.flatnonzero(np.isin(m.dof_bodyid, sorted(chain))))
    return out


def layout_of(m: mujoco.MjModel) -> Layout:
    idx = model_lib.indices(m)
    rng = np.array([m.jnt_range[m.joint(n).id] for n in names.PASSIVE_JOINTS])
    return Layout(active_qpos=idx.active_qpos, active_dof=idx.active_dof, passive_qpos=idx.passive_qpos,
                  passive_dof=idx.passive_dof, gh_qpos=idx.gh_qpos, gh_dof=idx.gh_dof,
                  passive_lo=tuple(float(x) for x in rng[:, 0]), passive_hi=tuple(float(x) for x in rng[:, 1]),
                  nv=m.nv)


class Simulator:
    """Static parts of the simulation of one side and sex: model, indices, step and rollout.

    Build once and reuse: every method is pure in its array arguments, so one
    compiled rollout serves all parameter sets, participants and trials.
    """

    def __init__(self, side: str = "right", sex: str = "male", substeps: int = 10, timestep: float | None = None,
                 unroll: int | None = None):
        """``unroll``: steps of the inner (between log samples) scan fused into one loop iteration.

        On a GPU every loop iteration costs a device-host round trip for its predicate and the
        step's kernels launch one by one, so the default there unrolls the whole interval; on a
        CPU unrolling only multiplies the compile time, so the default is 1.  The results do not
        depend on it.
        """
        if substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.side, self.sex, self.substeps = side, sex, substeps
        if unroll is None:
            unroll = 1 if jax.default_backend() == "cpu" else max(substeps - 1, 1)
        self.unroll = int(unroll)
        self.mj = model_lib.base_model(side)
        if timestep is not None:
            if not 1e-4 <= timestep <= 5e-3:
                raise ValueError(f"timestep {timestep} s is outside 0.1-5 ms")
            self.mj = copy.copy(self.mj)
            self.mj.opt.timestep = timestep
        self.mx = model_lib.put_model(self.mj)
        self.idx = model_lib.indices(self.mj)
        self.layout = layout_of(self.mj)
        self.dt = float(self.mj.opt.timestep)
        self.log_dt = self.dt * substeps
        self._site_body = np.asarray(self.mj.site_bodyid)
        self._ancestor_dofs = _ancestor_dofs(self.mj)
        self._strapping_source = pose.strapping_source(self.mj)
        ball = np.flatnonzero(self.mj.jnt_type == mujoco.mjtJoint.mjJNT_BALL)
        self._balls = [(int(self.mj.jnt_qposadr[j]), int(self.mj.jnt_dofadr[j])) for j in ball]

    # -- state -------------------------------------------------------------
    def initial_qpos(self, q_ref0, xp=jnp) -> jax.Array:
        """Strapping pose (``model.pose``): exo at the reference, arm aligned with it, passive joints at zero.

        ``xp``: ``jax.numpy`` (traceable) or ``numpy`` (the native engine's rollouts: no JAX call).
        """
        return pose.strapping_qpos(self._strapping_source, q_ref0, self.side, xp)

    # -- one step ------------------------------------------------------------
    def _site_jacobian(self, d: mjx.Data, site: int):
        """Point and rotation Jacobians (nv, 3) of a site, as ``mjx.jac`` computes them.

        ``mjx.jac`` finds the site body's ancestors with a scan over the kinematic tree on every
        call; the tree is static, so the dof mask is computed once here in NumPy (the four cuff
        Jacobians were the largest part of a batched step on the GPU).
        """
        body = int(self._site_body[site])
        mask = self._ancestor_dofs[body]
        offset = d.site_xpos[site] - d.subtree_com[int(self.mj.body_rootid[body])]
        cdof = d.cdof[mask]
        jacp = jnp.zeros((self.mj.nv, 3), cdof.dtype).at[mask].set(cdof[:, 3:] + jnp.cross(cdof[:, :3], offset))
        jacr = jnp.zeros((self.mj.nv, 3), cdof.dtype).at[mask].set(cdof[:, :3])
        return jacp, jacr

    def snapshot(self, mx: mjx.Model, d: mjx.Data) -> Snapshot:
        """Kinematics after ``fwd_position`` in the layout the physics reads."""
        pairs = self.idx.cuff_sites
        exo_ids = np.array([a for a, _ in pairs])
        arm_ids = np.array([b for _, b in pairs])
        jp_e, jr_e = zip(*(self._site_jacobian(d, int(s)) for s in exo_ids))
        jp_a, jr_a = zip(*(self._site_jacobian(d, int(s)) for s in arm_ids))
        return Snapshot(qpos=d.qpos, qvel=d.qvel,
                        exo_pos=d.site_xpos[exo_ids], exo_rot=d.site_xmat[exo_ids].reshape(-1, 3, 3),
                        arm_pos=d.site_xpos[arm_ids], arm_rot=d.site_xmat[arm_ids].reshape(-1, 3, 3),
                        jacp_exo=jnp.stack(jp_e), jacr_exo=jnp.stack(jr_e),
                        jacp_arm=jnp.stack(jp_a), jacr_arm=jnp.stack(jr_a),
                        humerus_rot=d.xmat[self.idx.humerus_body].reshape(3, 3))

    def step(self, mx: mjx.Model, d: mjx.Data, state: TissueState, p: Params, cond: Condition,
             q_ref, qd_ref, cfg: SimConfig):
        """Advance one time step; returns ``(data, tissue state, StepForces)``."""
        d = mjx.fwd_position(mx, d)
        forces, state = generalized_forces(self.snapshot(mx, d), state, p, cond, q_ref, qd_ref, cfg, self.layout)
        mt = mx.replace(dof_damping=mx.dof_damping + forces.extra_damping)
        d = mjx.fwd_velocity(mt, d)
        d = d.replace(qfrc_applied=forces.qfrc_applied)
        d = mjx.fwd_actuation(mt, d)
        d = mjx.fwd_acceleration(mt, d)
        d = d.replace(qacc=d.qacc_smooth)
        return self.euler(mt, d), state, forces

    def euler(self, mx: mjx.Model, d: mjx.Data) -> mjx.Data:
        """``mjx.euler`` (damping implicit), with the ball joints turned as C MuJoCo turns them
        (:func:`quat_integrate`; MJX does not turn one slower than 1e-8 rad/s)."""
        d_next = mjx.euler(mx, d)
        qpos = d_next.qpos
        for qa, va in self._balls:
            qpos = qpos.at[qa:qa + 4].set(quat_integrate(d.qpos[qa:qa + 4], d_next.qvel[va:va + 3], self.dt))
        return d_next.replace(qpos=qpos)

    def sensor_torque(self, p: Params, qvel_before, qvel_after, forces: StepForces):
        a = jnp.array(self.idx.active_dof)
        w = qvel_before[a]
        return sensor_torque_nm(forces.drive_torque_nm, w, (qvel_after[a] - w) / self.dt, p.device.drives)

    # -- rollout -------------------------------------------------------------
    def rollout(self, p: Params, cond: Condition, q_ref, qd_ref, cfg: SimConfig) -> Trajectory:
        """Simulate a trial from the strapping pose at ``q_ref[0]``.

        ``q_ref``, ``qd_ref``: (T_steps, 5) at the simulation rate; T_steps is cut to a
        multiple of ``substeps``.  Returns one :class:`Trajectory` row per log sample.
        """
        q_ref = jnp.asarray(q_ref)
        dtype = self.mx.opt.timestep.dtype
        z0 = self.pack_state(self.initial_qpos(q_ref[0].astype(dtype)), jnp.zeros(self.mj.nv, dtype),
                             initial_tissue_state(dtype))
        return self.rollout_from(p, cond, q_ref, qd_ref, cfg, z0)[0]

    # The state a rollout carries, as one flat vector (multiple shooting starts segments from it):
    # qpos (nq), qvel (nv), the tissue's Maxwell-slip deflections (2 x N) and last axial displacements (2).
    @property
    def state_size(self) -> int:
        return self.mj.nq + self.mj.nv + 2 * len(HYSTERESIS_THRESHOLDS_M) + 2

    def state_scale(self) -> np.ndarray:
        """Typical size of each state entry (SI): 0.1 mm / mrad, 1 mm/s, 10 um of tissue slip."""
        return np.concatenate([np.full(self.mj.nq, 1e-4), np.full(self.mj.nv, 1e-3),
                               np.full(2 * len(HYSTERESIS_THRESHOLDS_M) + 2, 1e-5)])

    def pack_state(self, qpos, qvel, tissue: TissueState) -> jax.Array:
        return jnp.concatenate([qpos, qvel, tissue.slip_m.ravel(), tissue.axial_prev_m])

    def unpack_state(self, z):
        nq, nv, n = self.mj.nq, self.mj.nv, len(HYSTERESIS_THRESHOLDS_M)
        return z[:nq], z[nq:nq + nv], TissueState(z[nq + nv:nq + nv + 2 * n].reshape(2, n), z[nq + nv + 2 * n:])

    def rollout_from(self, p: Params, cond: Condition, q_ref, qd_ref, cfg: SimConfig, z0):
        """:meth:`rollout` from the packed state ``z0`` (:meth:`pack_state`); returns ``(Trajectory, z_end)``.

        ``z_end`` is the state after the last simulated step, where the next segment of a
        multiple-shooting fit starts.  Trajectory times count from this call's start.
        """
        q_ref, qd_ref = jnp.asarray(q_ref), jnp.asarray(qd_ref)
        dtype = self.mx.opt.timestep.dtype
        n_log = q_ref.shape[0] // self.substeps
        shape = (n_log, self.substeps, 5)
        q_ref = q_ref[: n_log * self.substeps].reshape(shape).astype(dtype)
        qd_ref = qd_ref[: n_log * self.substeps].reshape(shape).astype(dtype)
        mx = model_lib.apply(self.mx, self.mj, p, self.sex)
        qpos0, qvel0, state0 = self.unpack_state(jnp.asarray(z0, dtype))
        d0 = mjx.make_data(mx).replace(qpos=qpos0, qvel=qvel0)

        def interval(carry, refs):
            d, state = carry
            qr, qdr = refs
            q0, v0 = d.qpos, d.qvel
            d, state, forces = self.step(mx, d, state, p, cond, qr[0], qdr[0], cfg)
            row = (q0, v0, qr[0], self.sensor_torque(p, v0, d.qvel, forces), forces.tissue_force_n)

            def sub(c, r):
                dd, ss, _ = self.step(mx, c[0], c[1], p, cond, r[0], r[1], cfg)
                return (dd, ss), None

            (d, state), _ = jax.lax.scan(sub, (d, state), (qr[1:], qdr[1:]), unroll=self.unroll)
            return (d, state), row

        interval = jax.checkpoint(interval)
        (d_end, s_end), (qpos, qvel, qr0, torque, tissue) = jax.lax.scan(interval, (d0, state0), (q_ref, qd_ref))
        time = jnp.arange(n_log, dtype=dtype) * self.log_dt
        return Trajectory(time, qpos, qvel, qr0, torque, tissue), self.pack_state(d_end.qpos, d_end.qvel, s_end)


def quat_integrate(quat, w, h):
    """``quat`` (4,) turned by the angular velocity ``w`` (3,, local frame) for ``h`` seconds, as C
    MuJoCo's ``mju_quatIntegrate`` does: by the angle ``h |w|`` about ``w / |w|``, then normalised.

    ``mjx.euler`` (mujoco-mjx 3.17, ``math.quat_integrate``) takes ``|w|`` as 0 whenever every
    component of ``w`` is within 1e-8 rad/s (``math.norm`` tests ``jnp.allclose(w, 0)``): a ball
    joint creeping slower than that stands still in MJX and turns in C MuJoCo, the one place where
    the two engines differ by more than rounding (tests/test_parity.py).  Written with
    ``sinc(h |w| / 2)`` (its series near 0), so its derivatives are right at ``w = 0`` too.
    """
    a2 = 0.25 * h * h * (w @ w)                              # (h |w| / 2)^2
    small = a2 < 1e-8                                        # the series is exact to rounding below
    a = jnp.sqrt(jnp.where(small, 1.0, a2))
    cos_a = jnp.where(small, 1.0 - a2 / 2.0 + a2 * a2 / 24.0, jnp.cos(a))
    sinc_a = jnp.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, jnp.sin(a) / a)
    q = pose.quat_mul(quat, jnp.concatenate([cos_a[None], (0.5 * h * sinc_a) * w]), jnp)
    return q / jnp.linalg.norm(q)


def passive_displacements(sim: Simulator, traj: Trajectory) -> jax.Array:
    """Slider positions d1-d4 [m], (T, 4)."""
    return traj.qpos[:, jnp.array(sim.idx.slider_qpos)]


def active_angles(sim: Simulator, traj: Trajectory) -> jax.Array:
    """R1-R5 angles [rad], (T, 5)."""
    return traj.qpos[:, jnp.array(sim.idx.active_qpos)]
