"""The simulated participant: the muscles of a healthy volunteer.

The strapping pose a trial starts from is ``model.pose`` (one definition for MJX, the native
engine and the plant).

Participant
    ``relaxed`` (no muscle torque: the device carries the arm) or ``active``: shoulder and elbow
    muscles (pure couples on the humerus/forearm, MuJoCo ``xfrc_applied``) compensate ``effort``
    of the arm's own weight and track the task's humeral orientation with a PD, starting when
    every drive is enabled -- the healthy volunteer of the paper moving with the device.
    ``active`` holds all three axes of the humeral orientation equally stiffly; ``adapting`` is the
    same volunteer who, as the paper's did (§5: "participants adjusted their posture to fit and
    reduce constraint forces"), holds only the task's elevation stiffly and yields to the device in
    the other two axes (plane of elevation and axial rotation, ``k_off_task_nm_per_rad``).  The
    muscles' damping is joint damping (:meth:`Participant.joint_damping`), integrated implicitly.

NumPy and MuJoCo only: no JAX (``experiments.protocol`` makes the task's reference).
"""

from __future__ import annotations

import mujoco
import numpy as np

from coexos_id.control.profile import PARTICIPANTS
from coexos_id.model import names
from coexos_id.model.pose import shoulder_quat


def _cross(a, b) -> np.ndarray:
    """a x b of 3-vectors (cheaper than ``np.cross`` for one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class Participant:
    """Muscle couples of the participant's arm (none for ``relaxed``); ``m``: the scene's model
    (any model of it: the ids of its bodies and joints are read), its time step the plant's."""

    def __init__(self, kind: str, m: mujoco.MjModel, spec, *, side: str = "right", effort: float = 1.0,
                 k_shoulder_nm_per_rad: float = 100.0, d_shoulder_nm_s_per_rad: float = 10.0,
                 k_elbow_nm_per_rad: float = 30.0, d_elbow_nm_s_per_rad: float = 3.0,
                 k_off_task_nm_per_rad: float = 10.0):
        if kind not in PARTICIPANTS:
            raise ValueError(f"participant must be one of {PARTICIPANTS}, got {kind!r}")
        self.kind, self.effort = kind, float(effort)
        self.k_s, self.d_s, self.k_e, self.d_e = k_shoulder_nm_per_rad, d_shoulder_nm_s_per_rad, k_elbow_nm_per_rad, d_elbow_nm_s_per_rad
        self.k_off = k_shoulder_nm_per_rad if kind == "active" else k_off_task_nm_per_rad
        self.start_step: int | None = None
        if kind == "relaxed":
            return
        from coexos_id.experiments import protocol
        q_ref, _, _ = protocol.reference(spec, float(m.opt.timestep))
        self.R_des = np.empty((len(q_ref), 9))
        for k, qk in enumerate(shoulder_quat(q_ref, side)):
            mujoco.mju_quat2Mat(self.R_des[k], qk)
        self.R_des = self.R_des.reshape(-1, 3, 3)
        # the task's elevation axis: normal to the plane swept by the humerus's long axis (body z)
        axes = self.R_des[:, :, 2]
        far = int(np.argmax(np.arccos(np.clip(axes @ axes[0], -1.0, 1.0))))
        n = np.cross(axes[0], axes[far])
        self.task_axis = n / np.linalg.norm(n) if np.linalg.norm(n) > 1e-9 else np.zeros(3)
        self.elbow_ref = q_ref[:, 3]
        self.b_hum, self.b_fa, self.b_hand = (m.body(n).id for n in (names.HUMERUS, names.FOREARM, names.HAND))
        self.bodies = [self.b_hum, self.b_fa, self.b_hand]
        self.j_el, self.j_pr = m.joint(names.ELBOW).id, m.joint(names.PRONATION).id
        self.q_el, self.v_el = int(m.jnt_qposadr[self.j_el]), int(m.jnt_dofadr[self.j_el])
        self.q_pr, self.v_pr = int(m.jnt_qposadr[self.j_pr]), int(m.jnt_dofadr[self.j_pr])
        self.v_sh = int(m.jnt_dofadr[m.joint(names.SHOULDER).id])

    def joint_damping(self) -> dict[int, float]:
        """The muscles' damping as joint damping {dof: N*m*s/rad} -- integrated implicitly by MuJoCo
        (an explicit couple would be unstable about the humerus's long axis at 1 ms)."""
        if self.kind == "relaxed":
            return {}
        out = {self.v_sh + i: self.effort * self.d_s for i in range(3)}
        out[self.v_el] = self.effort * self.d_e
        out[self.v_pr] = self.effort * 0.3 * self.d_e
        return out

    def start(self, step: int) -> None:
        if self.start_step is None:
            self.start_step = step

    def apply(self, m, d, step: int) -> None:
        """Write the couples of plant step ``step`` into ``d.xfrc_applied`` (reads the kinematics
        and body velocities of ``d``: call it after the position and velocity stages)."""
        if self.kind == "relaxed":
            return
        k = 0 if self.start_step is None else min(step - self.start_step, len(self.R_des) - 1)
        g = m.opt.gravity
        mass = m.body_mass[self.bodies]                         # humerus, forearm, hand
        com = d.xipos[self.bodies]
        gh, elbow = d.xpos[self.b_hum], d.xpos[self.b_fa]
        tau_g = _cross(g, mass @ (com - gh))                    # = -sum_b (c_b - gh) x m_b g
        R_h = d.xmat[self.b_hum].reshape(3, 3)
        E = self.R_des[k] @ R_h.T
        err = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        on_task = (err @ self.task_axis) * self.task_axis
        tau_s = self.effort * (tau_g + self.k_s * on_task + self.k_off * (err - on_task))
        # elbow: about the hinge only (the rest is carried by the joint)
        R_fa = d.xmat[self.b_fa].reshape(3, 3)
        axis_e, axis_p = R_fa @ m.jnt_axis[self.j_el], R_fa @ m.jnt_axis[self.j_pr]
        grav_e = _cross(g, mass[1:] @ (com[1:] - elbow))
        t_e = self.effort * (grav_e @ axis_e + self.k_e * (self.elbow_ref[k] - d.qpos[self.q_el]))
        t_p = -self.effort * self.k_e * 0.3 * d.qpos[self.q_pr]
        pair = t_e * axis_e + t_p * axis_p
        d.xfrc_applied[self.b_hum, 3:] = tau_s - pair
        d.xfrc_applied[self.b_fa, 3:] = pair
