"""Physics beyond the MJCF: every force the simulation adds, as small pure functions.

Each force law is a pure ``jax.numpy`` function with units and shapes in its
docstring.  :func:`generalized_forces` assembles them for one simulation step
from a :class:`Snapshot` of the kinematics, which the MJX step (``sim.py``)
fills in; the native engine's C plugin (``native/coexos_plugin.c``) computes the
same maths in C (checked against this law to ~1e-13 by ``tests/test_native.py``).

Stiff velocity terms (Coulomb friction smoothed with a small velocity scale,
locks) are integrated *linearly implicitly*: their local slope ``dF/dv >= 0``
is added to ``dof_damping`` for the step, which MuJoCo's Euler integrator
treats implicitly, and the same slope times ``v`` is added back to the
explicit force so that the total force is the exact nonlinear one.  Without
this a 2.5 N Coulomb force smoothed over 1 mm/s on a 0.4 kg carriage would be
unstable at any practical time step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from coexos_id.model.params import HYSTERESIS_THRESHOLDS_M, Params
from coexos_id.physics import forcelaws
from coexos_id.pytree import frozen_pytree


@frozen_pytree
class SimConfig:
    """Numerical and control settings of a simulation (not identified; arrays so sweeps need no recompile)."""
    kp_nm_per_rad: jax.Array        # (5,) position gain of the drives' trajectory following
    kd_nm_s_per_rad: jax.Array      # (5,)
    slider_v_eps_m_s: jax.Array     # tanh velocity scale of slider Coulomb friction
    slider_v_stribeck_m_s: jax.Array
    drive_w_eps_rad_s: jax.Array
    drive_w_stribeck_rad_s: jax.Array
    stop_stiffness_n_per_m: jax.Array      # slider end stops
    stop_stiffness_nm_per_rad: jax.Array   # cuff-rotation end stops
    stop_width_m: jax.Array                # width of the quadratic onset (rotations: same number in rad)
    lock_stiffness: jax.Array       # (6,) N/m or N*m/rad, order names.PASSIVE_JOINTS
    lock_damping: jax.Array         # (6,) N*s/m or N*m*s/rad
    slip_smoothing: jax.Array       # width of the play operators' saturation, fraction of each threshold
    slip_direction_eps_m: jax.Array  # displacement increment below which a reversal is blended


def default_sim_config() -> SimConfig:
    a = lambda *x: jnp.asarray(x, dtype=float) if len(x) > 1 else jnp.asarray(x[0], dtype=float)
    return SimConfig(
        kp_nm_per_rad=a(3000.0, 4000.0, 1500.0, 800.0, 600.0),
        kd_nm_s_per_rad=a(150.0, 200.0, 60.0, 30.0, 25.0),
        slider_v_eps_m_s=a(1e-3), slider_v_stribeck_m_s=a(5e-3),
        drive_w_eps_rad_s=a(2e-3), drive_w_stribeck_rad_s=a(forcelaws.DRIVE_W_STRIBECK_RAD_S),
        stop_stiffness_n_per_m=a(1e5), stop_stiffness_nm_per_rad=a(200.0), stop_width_m=a(1e-3),
        lock_stiffness=a(1e5, 1e5, 1e5, 1e5, 200.0, 200.0),
        lock_damping=a(400.0, 400.0, 200.0, 200.0, 0.5, 0.5),
        slip_smoothing=a(forcelaws.SLIP_SMOOTHING), slip_direction_eps_m=a(forcelaws.SLIP_DIRECTION_EPS_M))


@frozen_pytree
class Condition:
    """Experimental condition of one trial (paper §4)."""
    lock: jax.Array              # (6,) 1 = locked, order names.PASSIVE_JOINTS
    strapped: jax.Array          # (2,) 1 = cuff strapped to the arm, order names.CUFFS


@frozen_pytree
class TissueState:
    """Hysteresis state carried through the scan."""
    slip_m: jax.Array            # (2, N) deflection of each Maxwell-slip element [m]
    axial_prev_m: jax.Array      # (2,) axial relative displacement at the previous step [m]


def initial_tissue_state(dtype=float) -> TissueState:
    n = len(HYSTERESIS_THRESHOLDS_M)
    return TissueState(jnp.zeros((2, n), dtype), jnp.zeros((2,), dtype))


@frozen_pytree
class Snapshot:
    """Kinematics of one instant, filled by MJX or by C MuJoCo.

    Jacobians are (2, nv, 3): per cuff, the Jacobian of the site point (``p``)
    or frame rotation (``r``) of the exo cuff (``exo``) and arm strap (``arm``).
    """
    qpos: jax.Array
    qvel: jax.Array
    exo_pos: jax.Array           # (2, 3) world positions of the exo cuff sites
    exo_rot: jax.Array           # (2, 3, 3) their frames (columns = axes in world)
    arm_pos: jax.Array           # (2, 3)
    arm_rot: jax.Array           # (2, 3, 3)
    jacp_exo: jax.Array
    jacr_exo: jax.Array
    jacp_arm: jax.Array
    jacr_arm: jax.Array
    humerus_rot: jax.Array       # (3, 3)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static description of where things are in qpos/qvel (from ``model.indices``) and the ranges."""
    active_qpos: tuple[int, ...]
    active_dof: tuple[int, ...]
    passive_qpos: tuple[int, ...]
    passive_dof: tuple[int, ...]
    gh_qpos: tuple[int, ...]
    gh_dof: tuple[int, ...]
    passive_lo: tuple[float, ...]
    passive_hi: tuple[float, ...]
    nv: int


# ---------------------------------------------------------------------------
# Force laws

def smooth_friction(v, coulomb, stribeck, v_eps, v_stribeck):
    """``forcelaws.smooth_friction`` in JAX: force [N or N*m] and implicit slope. (n,) -> (n,), (n,)"""
    return forcelaws.smooth_friction(v, coulomb, stribeck, v_eps, v_stribeck, jnp)


spring_force = forcelaws.spring_force        # linear spring with preload [N], ``-(k q + preload)``


def end_stop_force(q, lo, hi, stiffness, width):
    """Smooth one-sided end stops [N or N*m], zero inside [lo, hi]. (n,) -> (n,)

    Penetration ``x`` is resisted by ``k x^2 / (2 w)`` for ``x < w`` and by
    ``k (x - w/2)`` beyond: C1, no force at all inside the range.
    """
    def ramp(x):
        x = jnp.maximum(x, 0.0)
        return jnp.where(x < width, stiffness * x**2 / (2.0 * width), stiffness * (x - 0.5 * width))
    return ramp(lo - q) - ramp(q - hi)


def play_update(slip, du, thresholds, smoothing, eps):
    """``forcelaws.play_update`` in JAX: one step of the Maxwell-slip bank. (..., N), (...) -> (..., N)"""
    return forcelaws.play_update(slip, du, thresholds, smoothing, eps, jnp)


def small_rotation_vector(r_rel):
    """``forcelaws.small_rotation_vector`` in JAX. (3,3) -> (3,)"""
    return forcelaws.small_rotation_vector(r_rel, jnp)


def humeral_elevation_rad(humerus_rot):
    """``forcelaws.humeral_elevation_rad`` in JAX: the humerus's angle from the downward vertical [rad]."""
    return forcelaws.humeral_elevation_rad(humerus_rot, jnp)


def girdle_force(q_gh, humerus_rot, l0_m, stiffness):
    """``forcelaws.girdle_force`` in JAX: the GH pulled towards Eq. 5 at the humeral elevation [N]. (3,) -> (3,)"""
    return forcelaws.girdle_force(q_gh, forcelaws.girdle_target_m(humerus_rot, l0_m, jnp), stiffness)


def tissue_wrench(exo_pos, exo_rot, arm_pos, arm_rot, v_rel, w_rel, slip, axial_prev, tissue, cuff, cfg):
    """``forcelaws.tissue_wrench`` in JAX with the smoothing of ``cfg``: (force, torque, slip, axial, local force)."""
    return forcelaws.tissue_wrench(exo_pos, exo_rot, arm_pos, arm_rot, v_rel, w_rel, slip, axial_prev, tissue, cuff,
                                   cfg.slip_smoothing, cfg.slip_direction_eps_m, jnp)


def sensor_torque_nm(drive_torque_nm, w_rad_s, acc_rad_s2, drives):
    """Output-side torque sensors of R1-R5 [N*m]. (5,) -> (5,)

    The sensor sits between gearbox and link (§2.2): it reads the motor torque
    after the gear's Coulomb friction, less the viscous loss and the torque
    that accelerates the reflected rotor inertia.  The R2 balance spring acts
    on the link in parallel, so the sensor does not see it.
    """
    return drive_torque_nm - drives.viscous_nm_s_per_rad * w_rad_s - drives.armature_kg_m2 * acc_rad_s2


# ---------------------------------------------------------------------------
# Assembly

@frozen_pytree
class StepForces:
    qfrc_applied: jax.Array      # (nv,)
    extra_damping: jax.Array     # (nv,) added to dof_damping for this step
    drive_torque_nm: jax.Array   # (5,) motor torque after gear Coulomb friction (PD + friction; no viscous, no balance)
    tissue_force_n: jax.Array    # (2, 3) force on the arm in the cuff frame (x, y radial; z axial)


def generalized_forces(snap: Snapshot, state: TissueState, p: Params, cond: Condition,
                       q_ref, qd_ref, cfg: SimConfig, lay: Layout):
    """All explicit forces of one step -> (:class:`StepForces`, new :class:`TissueState`)."""
    qpos, qvel = snap.qpos, snap.qvel
    dt = qvel.dtype
    qfrc = jnp.zeros(lay.nv, dt)
    damp = jnp.zeros(lay.nv, dt)
    sl, dr, tis = p.device.sliders, p.device.drives, p.participant.tissue
    a_q, a_d = jnp.array(lay.active_qpos), jnp.array(lay.active_dof)
    p_q, p_d = jnp.array(lay.passive_qpos), jnp.array(lay.passive_dof)

    # Drives: trajectory following + Coulomb/Stribeck (viscous is dof_damping) + R2 balance spring.
    q, w = qpos[a_q], qvel[a_d]
    pd = cfg.kp_nm_per_rad * (q_ref - q) + cfg.kd_nm_s_per_rad * (qd_ref - w)
    fric, slope = smooth_friction(w, dr.coulomb_nm, dr.stribeck_nm, cfg.drive_w_eps_rad_s,
                                  cfg.drive_w_stribeck_rad_s)
    balance = jnp.zeros(5, dt).at[1].set(forcelaws.balance_spring_torque(q[1], dr.balance_r2_nm, jnp))
    drive = pd + fric + balance
    qfrc = qfrc.at[a_d].add(drive + slope * w)
    damp = damp.at[a_d].add(slope)

    # Passive joints: sliders (spring, friction) and cuff rotations; stops and locks on all six.
    qp, vp = qpos[p_q], qvel[p_d]
    lo, hi = jnp.asarray(lay.passive_lo, dt), jnp.asarray(lay.passive_hi, dt)
    is_slider = jnp.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0], dt)
    k_stop = is_slider * cfg.stop_stiffness_n_per_m + (1 - is_slider) * cfg.stop_stiffness_nm_per_rad
    f_pas = end_stop_force(qp, lo, hi, k_stop, cfg.stop_width_m) - cond.lock * cfg.lock_stiffness * qp
    f_spring = spring_force(qp[:4], sl.stiffness_n_per_m, sl.preload_n)
    f_fric, s_fric = smooth_friction(vp[:4], sl.coulomb_n, sl.stribeck_n, cfg.slider_v_eps_m_s, cfg.slider_v_stribeck_m_s)
    f_pas = f_pas.at[:4].add(f_spring + f_fric + s_fric * vp[:4])
    qfrc = qfrc.at[p_d].add(f_pas)
    damp = damp.at[p_d].add(cond.lock * cfg.lock_damping).at[p_d[:4]].add(s_fric)

    # Shoulder girdle.
    g_q, g_d = jnp.array(lay.gh_qpos), jnp.array(lay.gh_dof)
    sh = p.participant.shoulder
    qfrc = qfrc.at[g_d].add(girdle_force(qpos[g_q], snap.humerus_rot, sh.l0_m, sh.girdle_stiffness_n_per_m))

    # Tissue at the cuffs.
    engaged = cond.strapped.astype(dt)
    slips, axials, local_forces = [], [], []
    for c in range(2):
        v_rel = qvel @ (snap.jacp_arm[c] - snap.jacp_exo[c])
        w_rel = qvel @ (snap.jacr_arm[c] - snap.jacr_exo[c])
        f, t, s, ax, f_loc = tissue_wrench(snap.exo_pos[c], snap.exo_rot[c], snap.arm_pos[c], snap.arm_rot[c],
                                           v_rel, w_rel, state.slip_m[c], state.axial_prev_m[c], tis, c, cfg)
        f, t = engaged[c] * f, engaged[c] * t
        qfrc = qfrc + snap.jacp_arm[c] @ f + snap.jacr_arm[c] @ t - snap.jacp_exo[c] @ f - snap.jacr_exo[c] @ t
        slips.append(s)
        axials.append(ax)
        local_forces.append(engaged[c] * f_loc)
    new_state = TissueState(jnp.stack(slips), jnp.stack(axials))
    return StepForces(qfrc, damp, pd + fric, jnp.stack(local_forces)), new_state
