"""The model's force laws, written once for JAX and for NumPy.

Every function takes the array namespace ``xp``: ``jax.numpy`` inside the differentiable MJX step
(``coexos_id.physics.forces``), ``numpy`` inside the control loop and the C-MuJoCo plant
(``coexos_id.control``), which must not import JAX.  Only operations that both namespaces share
are used here, so the two are the same law, not twins (``tests/test_control_compensation.py``
evaluates both on the same inputs).  This module imports no JAX.
"""

from __future__ import annotations

import numpy as np

from coexos_id.model import kinematics

# Fixed thresholds of the tissue's Maxwell-slip bank [m] (the weights are parameters).
HYSTERESIS_THRESHOLDS_M = (0.5e-3, 1e-3, 2e-3, 4e-3, 8e-3, 16e-3)

# Smoothing of the laws that the simulation and the controller share (the defaults of
# ``physics.forces.SimConfig``; the controller, which has no SimConfig, takes them from here).
SLIP_SMOOTHING = 0.1               # play operators' saturation width, fraction of each threshold
SLIP_DIRECTION_EPS_M = 1e-7        # displacement increment below which a reversal is blended
DRIVE_W_STRIBECK_RAD_S = 1e-2      # Stribeck velocity of the drives' friction


def spring_force(q, stiffness, preload):
    """Linear spring with preload [N]: ``-(k q + preload)``. (n,) -> (n,)  (Plain arithmetic: any namespace.)"""
    return -(stiffness * q + preload)


def balance_spring_torque(q_r2, balance_r2_nm, xp=np):
    """Torque of R2's balance spring on the link [N*m]: ``balance * sin(q_R2)`` (scalar)."""
    return balance_r2_nm * xp.sin(q_r2)


def humeral_elevation_rad(humerus_rot, xp=np):
    """Angle of the humerus's distal axis (-z of its frame) from the downward vertical [rad]. (3,3) -> ()"""
    cos_phi = humerus_rot[2, 2]
    sin_phi = xp.sqrt(humerus_rot[0, 2] ** 2 + humerus_rot[1, 2] ** 2 + 1e-12)
    return xp.arctan2(sin_phi, cos_phi)


def girdle_target_m(humerus_rot, l0_m, xp=np):
    """Where the shoulder girdle pulls the GH: Eq. 5 at the humeral elevation, displacement from
    phi = 0 [m] (``kinematics.gh_displacement_m``). (3,3) -> (3,)"""
    return kinematics.gh_displacement_m(humeral_elevation_rad(humerus_rot, xp), l0_m, xp)


def girdle_force(q_gh, target_m, stiffness):
    """Shoulder girdle pulling the GH towards ``target_m`` (:func:`girdle_target_m`) [N]; its damping
    is joint damping. (3,) -> (3,)  (Plain arithmetic: any namespace.)"""
    return -stiffness * (q_gh - target_m)


def smooth_friction_force(v, coulomb, stribeck, v_eps, v_stribeck, xp=np):
    """Smoothed Coulomb + Stribeck friction [N or N*m]: ``-(coulomb + stribeck exp(-(v/v_s)^2)) tanh(v/v_eps)``."""
    return -(coulomb + stribeck * xp.exp(-((v / v_stribeck) ** 2))) * xp.tanh(v / v_eps)


def smooth_friction(v, coulomb, stribeck, v_eps, v_stribeck, xp=np):
    """:func:`smooth_friction_force` and its implicit slope. (n,) -> (n,), (n,)

    The slope returned is ``max(0, -df/dv)``, the part that is safe to integrate implicitly.
    """
    decay = xp.exp(-((v / v_stribeck) ** 2))
    mag = coulomb + stribeck * decay
    th = xp.tanh(v / v_eps)
    dmag = stribeck * decay * (-2.0 * v / v_stribeck**2)
    slope = mag * (1.0 - th**2) / v_eps + dmag * th
    return smooth_friction_force(v, coulomb, stribeck, v_eps, v_stribeck, xp), xp.maximum(slope, 0.0)


def play_update(slip, du, thresholds, smoothing, eps, xp=np):
    """One step of a smoothed Maxwell-slip / play-operator bank. (..., N), (...) -> (..., N)

    Each element's deflection follows the input increment ``du`` while it is
    inside ``[-r, r]`` and stops at the threshold in the direction of motion:
    ``slip + du * g``, where the gain ``g`` falls from 1 to 0 over
    ``[r - s, r + s]`` (a C1 smoothstep, ``s = smoothing * r``) in the current
    direction of motion, blended over ``|du| ~ eps`` at reversals.  Properties:
    no change at all when ``du = 0`` (no creep at rest), rate-independent, and
    the deflection never exceeds ``r + s``.
    """
    s = smoothing * thresholds
    du_ = xp.asarray(du)[..., None]

    def gain(x):   # x: deflection in the direction of motion
        t = xp.clip((x - (thresholds - s)) / (2.0 * s), 0.0, 1.0)
        return 1.0 - t * t * (3.0 - 2.0 * t)

    forward = 0.5 * (1.0 + xp.tanh(0.5 * du_ / eps))      # sigmoid(du / eps), overflow-free
    return slip + du_ * (forward * gain(slip) + (1.0 - forward) * gain(-slip))


def small_rotation_vector(r_rel, xp=np):
    """Rotation vector of a relative rotation, ``vee(R - R^T) / 2`` (exact to second order). (3,3) -> (3,)"""
    return 0.5 * xp.stack([r_rel[2, 1] - r_rel[1, 2], r_rel[0, 2] - r_rel[2, 0], r_rel[1, 0] - r_rel[0, 1]])


def tissue_wrench(exo_pos, exo_rot, arm_pos, arm_rot, v_rel, w_rel, slip, axial_prev, tissue, cuff: int,
                  slip_smoothing, slip_eps, xp=np):
    """Force and torque of the tissue on the arm at one cuff, in world axes.

    ``tissue``: anything with the fields of ``params.Tissue`` (arrays indexed by cuff).
    ``v_rel``/``w_rel``: velocity of the arm strap relative to the exo cuff (world, (3,)).
    Returns ``(force (3,), torque (3,), new slip (N,), axial (scalar), local force (3,))``.
    The cuff frame's z axis is the segment axis: axially the Maxwell-slip bank in parallel with
    a spring and a damper (elasto-plastic), radially a spring and a damper, and rotational
    springs (tilt about x and y, torsion about z) with one damping.
    """
    d_local = exo_rot.T @ (arm_pos - exo_pos)
    v_local = exo_rot.T @ v_rel
    axial = d_local[2]
    thresholds = xp.asarray(HYSTERESIS_THRESHOLDS_M, dtype=d_local.dtype)
    new_slip = play_update(slip, axial - axial_prev, thresholds, slip_smoothing, slip_eps, xp)
    f_axial = (tissue.hysteresis_n_per_m[cuff] @ new_slip + tissue.elastic_n_per_m[cuff] * axial
               + tissue.viscous_n_s_per_m[cuff] * v_local[2])
    f_radial = tissue.radial_stiffness_n_per_m[cuff] * d_local[:2] + tissue.radial_damping_n_s_per_m[cuff] * v_local[:2]
    f_local = -xp.concatenate([f_radial, xp.reshape(f_axial, (1,))])
    theta = small_rotation_vector(exo_rot.T @ arm_rot, xp)
    k_rot = xp.stack([tissue.tilt_nm_per_rad[cuff], tissue.tilt_nm_per_rad[cuff], tissue.torsion_nm_per_rad[cuff]])
    t_local = -(k_rot * theta + tissue.rotational_damping_nm_s_per_rad[cuff] * (exo_rot.T @ w_rel))
    return exo_rot @ f_local, exo_rot @ t_local, new_slip, axial, f_local
