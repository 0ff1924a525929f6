"""The strapping pose: where a trial starts, in NumPy or JAX (no JAX import here).

The exoskeleton at the reference ``q_ref0`` = (R1..R5), the arm aligned with it -- the shoulder's
quaternion ``Rz(R1) R-y(R2) R-z(R3)`` (axial vectors mirrored for a left arm, see
``build.mirror_spec``), elbow = R4, pronation = R5 -- and every passive joint at zero.  Used by the
MJX simulator (``physics.sim.Simulator.initial_qpos``, traceable), the native engine's rollouts and
the simulated device's plant (NumPy).
"""

from __future__ import annotations

import mujoco
import numpy as np

from coexos_id.model import names


def quat_axis_angle(axis, angle, xp=np):
    """Rotations by ``angle`` (...,) [rad] about the fixed unit ``axis`` (3,) -> (..., 4) quaternions (w, x, y, z)."""
    angle = xp.asarray(angle)
    half = 0.5 * angle[..., None]
    return xp.concatenate([xp.cos(half), xp.asarray(axis, dtype=angle.dtype) * xp.sin(half)], axis=-1)


def quat_mul(a, b, xp=np):
    """Hamilton product of (..., 4) quaternions."""
    w1, x1, y1, z1 = (a[..., i] for i in range(4))
    w2, x2, y2, z2 = (b[..., i] for i in range(4))
    return xp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def shoulder_quat(q_ref, side: str = "right", xp=np):
    """The shoulder's quaternion aligned with R1-R3 of ``q_ref`` (..., 5) -> (..., 4)."""
    q = xp.asarray(q_ref)
    quat = quat_mul(quat_mul(quat_axis_angle([0, 0, 1], q[..., 0], xp), quat_axis_angle([0, -1, 0], q[..., 1], xp), xp),
                    quat_axis_angle([0, 0, -1], q[..., 2], xp), xp)
    if side == "left":
        quat = quat * xp.asarray([1.0, 1.0, -1.0, -1.0], dtype=quat.dtype)
    return quat


def strapping_source(m: mujoco.MjModel) -> np.ndarray:
    """For each qpos entry of ``m``, where :func:`strapping_qpos` takes it from in
    ``[0, q_ref0 (5), shoulder quaternion (4), R4, R5]`` (0: zero) -- a gather, the same in NumPy and JAX."""
    jq = lambda n: int(m.jnt_qposadr[m.joint(n).id])
    src = np.zeros(m.nq, dtype=int)
    src[[jq(n) for n in names.ACTIVE_JOINTS]] = np.arange(1, 6)
    sh = jq(names.SHOULDER)
    src[sh:sh + 4] = np.arange(6, 10)
    src[jq(names.ELBOW)], src[jq(names.PRONATION)] = 10, 11
    return src


def strapping_qpos(source: np.ndarray, q_ref0, side: str = "right", xp=np):
    """The strapping pose (nq,) at ``q_ref0`` (5,) [rad]; ``source``: :func:`strapping_source` of the model."""
    q = xp.asarray(q_ref0)
    values = xp.concatenate([xp.zeros(1, q.dtype), q, shoulder_quat(q, side, xp), q[3:5]])
    return values[source]
