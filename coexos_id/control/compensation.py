"""Feed-forward torques of R1-R5 from the identified model: Pinocchio + NumPy, no JAX.

Built once from an identified model (outside the control loop: Pinocchio models from its MJCF, a
table of the GH kinematics); evaluated every cycle from the five measured joint angles and velocities::

    tau_ff = gravity of the exoskeleton (- the R2 balance spring, which acts in parallel)
           + arm_support * J_exo^T F_support     F_support: cuff wrenches that hold the relaxed arm
           + friction_gain * drive friction      smooth Coulomb/Stribeck + viscous (identified)
           + misalignment_gain * J_exo^T F_mis   F_mis: tissue wrenches of the predicted GH displacement

Everything the controller does not measure is estimated from the identified model by
``equilibrium.ArmEquilibrium`` (GH from Eq. 5, passive joints, the arm's rest on its supports);
the support wrenches are its linear-elastic distribution of the arm's weight over the cuffs and
the girdle, the misalignment wrenches the tissue model's at the predicted strap positions.  Every
force law is ``physics.forcelaws``' (the laws the MJX model uses), with NumPy.

A :class:`Compensator` is built from an ``identified.IdentifiedModel`` (no JAX) or from a
``Params`` (converted here, which imports ``model.build`` and so JAX).

A property of the Co-Exos geometry worth knowing: R1-R3 intersect at the exoskeleton's shoulder
centre o2 and the cuffs slide along lines through it, so an axial tissue force (GH displacement
along the arm) has no moment on R1-R3 and cannot be cancelled by the drives -- only the passive
joints relieve it (the paper's point).  The misalignment term acts through the rotational and
forearm components.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pinocchio as pin

from coexos_id.control.equilibrium import ArmEquilibrium, Estimate, Evaluation
from coexos_id.control.identified import IdentifiedModel
from coexos_id.physics.forcelaws import (
    DRIVE_W_STRIBECK_RAD_S,
    balance_spring_torque,
    smooth_friction_force,
)


@dataclasses.dataclass
class Terms:
    """Feed-forward torques of R1-R5 [N*m] by origin, and the predicted cuff wrenches on the arm."""
    gravity_nm: np.ndarray
    support_nm: np.ndarray
    friction_nm: np.ndarray
    misalignment_nm: np.ndarray
    support_wrench: np.ndarray         # (2, 6) force (world) and moment on the arm that carry its weight
    tissue_wrench: np.ndarray          # (2, 6) misalignment wrench on the arm (world)
    estimate: Estimate
    residual: float                    # norm of the equilibrium residual after the update [N, N*m]


class Compensator(ArmEquilibrium):
    """The controller's model of exoskeleton + arm (one participant, one side, one condition):
    the arm's equilibrium (:class:`equilibrium.ArmEquilibrium`) and the feed-forward terms.

    ``model``: an ``IdentifiedModel``, or a ``Params`` for side ``side`` and sex ``sex`` (default
    right, male).  ``locked`` (6,) and ``strapped`` (2,) as in ``physics.Condition``.
    """

    def __init__(self, model, *, side: str | None = None, sex: str | None = None, locked=None,
                 strapped=(1.0, 1.0), friction_w_eps_rad_s: float = 0.05, workdir: str | Path | None = None):
        if not isinstance(model, IdentifiedModel):
            model = IdentifiedModel.from_params(model, side=side or "right", sex=sex or "male")
        elif (side or model.side, sex or model.sex) != (model.side, model.sex):
            raise ValueError(f"the identified model is of a {model.sex} {model.side} arm, not a "
                             f"{sex or model.sex} {side or model.side} one; build it for that side and sex")
        super().__init__(model, locked=locked, strapped=strapped, workdir=workdir)
        self.w_eps = float(friction_w_eps_rad_s)
        self.w_stribeck = DRIVE_W_STRIBECK_RAD_S
        dr = model.params.device.drives
        self.coulomb = dr.coulomb_nm
        self.stribeck = getattr(dr, "stribeck_nm", np.zeros(5))
        self.viscous = dr.viscous_nm_s_per_rad
        self.balance_r2 = float(dr.balance_r2_nm)

    def gravity(self, q_exo) -> np.ndarray:
        """Drive torques that hold the exoskeleton against gravity, less the R2 balance spring. (5,)"""
        g = pin.computeGeneralizedGravity(self.exo, self.exo_data, q_exo)[self.active_v]
        g[1] -= balance_spring_torque(q_exo[self.active_q[1]], self.balance_r2)
        return g

    def friction(self, w) -> np.ndarray:
        """Drive friction to overcome at velocity ``w`` [rad/s] (minus the friction force). (5,)"""
        w = np.asarray(w, float)
        return -smooth_friction_force(w, self.coulomb, self.stribeck, self.w_eps, self.w_stribeck) + self.viscous * w

    def support(self, est: Estimate, ev: Evaluation) -> np.ndarray:
        """Cuff wrenches on the arm (2, 6) that carry the arm's weight: the linear elastic response of
        the equilibrium to the arm's gravity (tissue, springs and girdle share it by stiffness)."""
        return ev.support

    def torque_of(self, wrenches_on_arm, J_exo) -> np.ndarray:
        """Drive torques that apply ``wrenches_on_arm`` (2, 6) to the arm through the cuffs (J^T). (5,)"""
        tau = np.zeros(self.exo.nv)
        for c in range(2):
            if self.strapped[c] > 0.5:
                tau += J_exo[c].T @ wrenches_on_arm[c]
        return tau[self.active_v]

    def terms(self, q_active, w_active, *, n_iter: int = 1, advance: bool = True, measured_d_m=None) -> Terms:
        est, ev = self.equilibrium(q_active, n_iter, advance=advance, measured_d_m=measured_d_m)
        W_sup = self.support(est, ev)
        return Terms(gravity_nm=self.gravity(est.q_exo), support_nm=self.torque_of(W_sup, ev.J_exo),
                     friction_nm=self.friction(w_active), misalignment_nm=self.torque_of(ev.W, ev.J_exo),
                     support_wrench=W_sup, tissue_wrench=ev.W, estimate=est, residual=ev.residual)

    def fast_terms(self, last: Terms, q_active, w_active) -> Terms:
        """Between model refreshes: gravity (at the new angles, last passive estimate) and friction
        recomputed, support and misalignment torques held from ``last``."""
        q_exo = last.estimate.q_exo.copy()
        q_exo[self.active_q] = q_active
        return dataclasses.replace(last, gravity_nm=self.gravity(q_exo), friction_nm=self.friction(w_active))

    def rest_torque(self, q_active, arm_support: float = 1.0, n_iter: int = 30, measured_d_m=None) -> np.ndarray:
        """Torque-sensor reading the model predicts at rest with the brakes holding (relaxed arm). (5,)"""
        t = self.terms(q_active, np.zeros(5), n_iter=n_iter, advance=False, measured_d_m=measured_d_m)
        return t.gravity_nm + arm_support * t.support_nm + t.misalignment_nm
