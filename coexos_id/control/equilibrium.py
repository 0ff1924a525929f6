"""The relaxed arm's quasi-static equilibrium on the exoskeleton: what the controller estimates of
the state it does not measure (Pinocchio + NumPy, no JAX).

At the measured R1-R5 angles, the unknowns -- the released passive joints, the GH slides and the
arm's orientation -- are where the arm strapped to the exoskeleton rests without its weight:

* tissue at the cuffs (``forcelaws.tissue_wrench``, the law the MJX model uses; Maxwell-slip state
  carried between cycles);
* slider springs with preload (``forcelaws.spring_force``) and the exoskeleton's own weight on the
  passive joints; passive joints held where they rest on an end stop and are pushed into it;
* the shoulder girdle pulling the GH towards the paper's Eq. 5 with the identified ``l0``
  (``forcelaws.girdle_force``; Eq. 5 tabulated once from ``model.kinematics`` in NumPy) at the
  humeral elevation (``forcelaws.humeral_elevation_rad``);
* the humerus pointing from the GH through the upper-arm cuff for the first guess (the arm is free
  to rotate about the GH, so radial tissue deflection relaxes; what remains is axial and rotational).

Each call takes ``n_iter`` Gauss-Newton steps from the previous solution (the pose moves little
between cycles) and returns the linear elastic response of the same system to the arm's weight:
the statically admissible cuff and girdle forces of least complementary energy (Menabrea).
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from coexos_id.control.identified import IdentifiedModel
from coexos_id.model import kinematics, names
from coexos_id.physics.forcelaws import (
    HYSTERESIS_THRESHOLDS_M,
    SLIP_DIRECTION_EPS_M,
    SLIP_SMOOTHING,
    girdle_force,
    humeral_elevation_rad,
    spring_force,
    tissue_wrench,
)

GH_TABLE_STEP_DEG = 0.05


def rotation_between(a, b):
    """Smallest rotation taking unit vector ``a`` to unit vector ``b`` (Rodrigues). (3,), (3,) -> (3,3)"""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-12:       # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _unit(v):
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v



@dataclasses.dataclass
class Estimate:
    """What the controller believes about the unmeasured state (SI, world frame)."""
    q_exo: np.ndarray          # (11,) Pinocchio configuration of the exoskeleton
    q_arm: np.ndarray          # (9,) of the arm: GH slides (3), shoulder quaternion (x, y, z, w), elbow, pronation
    passive: np.ndarray        # (6,) passive joints, order names.PASSIVE_JOINTS
    phi_rad: float             # humeral elevation


class ArmEquilibrium:
    """The equilibrium of the relaxed arm strapped to the exoskeleton (see the module docstring).

    ``locked`` (6,) and ``strapped`` (2,) as in ``physics.Condition``.
    """

    def __init__(self, model: IdentifiedModel, *, locked=None, strapped=(1.0, 1.0),
                 workdir: str | Path | None = None):
        self.side, self.sex = model.side, model.sex
        self.locked = np.ones(6) if locked is None else np.asarray(locked, float)
        self.strapped = np.asarray(strapped, float)
        self.slip_smoothing, self.slip_eps = SLIP_SMOOTHING, SLIP_DIRECTION_EPS_M
        sl, part = model.params.device.sliders, model.params.participant
        self.slider_k, self.slider_pre = sl.stiffness_n_per_m, sl.preload_n
        self.tissue = part.tissue
        self.l0 = float(part.shoulder.l0_m)
        self.girdle_k = float(part.shoulder.girdle_stiffness_n_per_m)
        # GH kinematics tabulated once (NumPy; never evaluated piecewise in the loop)
        self.gh_phi = np.radians(np.arange(-30.0, 180.0 + 1e-9, GH_TABLE_STEP_DEG))
        self.gh_table = np.asarray(kinematics.gh_displacement_m(self.gh_phi, self.l0, np), dtype=float)
        self.exo, self.arm = _pinocchio_models(model, workdir)
        mj = mujoco.MjModel.from_xml_string(model.exo_mjcf)
        self.passive_lo = np.array([mj.jnt_range[mj.joint(j).id][0] for j in names.PASSIVE_JOINTS])
        self.passive_hi = np.array([mj.jnt_range[mj.joint(j).id][1] for j in names.PASSIVE_JOINTS])
        self.exo_data, self.arm_data = self.exo.createData(), self.arm.createData()
        self._eyes: dict[int, np.ndarray] = {}
        self._index()
        self.reset()

    # -- layout --------------------------------------------------------------------------------
    def _index(self):
        ex, am = self.exo, self.arm
        jid = {n: ex.getJointId(n) for n in names.EXO_JOINTS}
        if any(i >= ex.njoints for i in jid.values()):
            raise RuntimeError(f"Pinocchio exo model lacks joints: {[n for n, i in jid.items() if i >= ex.njoints]}")
        self.jid = jid
        self.active_q = np.array([ex.joints[jid[n]].idx_q for n in names.ACTIVE_JOINTS])
        self.active_v = np.array([ex.joints[jid[n]].idx_v for n in names.ACTIVE_JOINTS])
        self.passive_q = np.array([ex.joints[jid[n]].idx_q for n in names.PASSIVE_JOINTS])
        self.passive_v = np.array([ex.joints[jid[n]].idx_v for n in names.PASSIVE_JOINTS])
        self.cuff_frames = [ex.getFrameId(a) for a, _ in names.CUFF_SITES]

        def joint_containing(key):
            for i in range(1, am.njoints):
                if key in am.names[i]:
                    return i, am.joints[i]
            raise RuntimeError(f"Pinocchio arm model has no joint named like {key!r}: {list(am.names)}")
        _, gh = joint_containing(names.GH_X)
        self.shoulder_jid, sh = joint_containing(names.SHOULDER)
        _, el = joint_containing(names.ELBOW)
        self.arm_gh_q, self.arm_gh_v = np.arange(gh.idx_q, gh.idx_q + 3), np.arange(gh.idx_v, gh.idx_v + 3)
        self.arm_quat_q = np.arange(sh.idx_q, sh.idx_q + 4)
        self.arm_elbow_q, self.arm_elbow_v = el.idx_q, el.idx_v      # elbow, then pronation
        self.strap_frames = [am.getFrameId(b) for _, b in names.CUFF_SITES]
        self.mirror = np.array([-1.0, 1.0, 1.0]) if self.side == "left" else np.ones(3)
        self.elbow_sign = 1.0 if self.side == "left" else -1.0     # hanging elbow angle, mirrored hinge axis

        # Unknowns of the equilibrium: free passive joints, then the arm's velocity coordinates
        # (elbow and pronation only when the forearm is strapped; a free forearm hangs).
        self._set_unknowns(np.zeros(6, bool))
        t = self.tissue
        self.k_axial = t.elastic_n_per_m + t.hysteresis_n_per_m.sum(axis=1)
        self.k_local = [np.array([t.radial_stiffness_n_per_m[c], t.radial_stiffness_n_per_m[c], self.k_axial[c],
                                  t.tilt_nm_per_rad[c], t.tilt_nm_per_rad[c], t.torsion_nm_per_rad[c]])
                        for c in range(2)]

    def _set_unknowns(self, measured) -> None:
        """Unknowns of the equilibrium: the free passive joints that are not measured, then the arm's
        velocity coordinates (elbow and pronation only when the forearm is strapped; a free forearm hangs)."""
        self._measured = np.asarray(measured, bool)
        self.free_passive = np.flatnonzero((self.locked < 0.5) & ~self._measured)
        arm_vars = list(range(self.arm.nv))
        if self.strapped[1] < 0.5:
            arm_vars = [v for v in arm_vars if v not in (self.arm_elbow_v, self.arm_elbow_v + 1)]
        self.arm_vars = np.array(arm_vars)
        self.k_passive = np.concatenate([self.slider_k, [0.0, 0.0]])[self.free_passive]
        self.pre_passive = np.concatenate([self.slider_pre, [0.0, 0.0]])[self.free_passive]
        self.diag_passive = np.arange(len(self.free_passive))
        self.gh_rows = np.array([len(self.free_passive) + int(np.flatnonzero(self.arm_vars == v)[0])
                                 for v in self.arm_gh_v])

    def reset(self) -> None:
        """Start of a session: forget the tissue's hysteresis state and the equilibrium."""
        self._slip = np.zeros((2, len(HYSTERESIS_THRESHOLDS_M)))
        self._axial_prev = np.zeros(2)
        self._passive = np.zeros(6)
        self._q_arm = None

    # -- kinematics ----------------------------------------------------------------------------
    def gh_displacement(self, phi_rad: float) -> np.ndarray:
        """Eq. 5 with the identified l0: GH displacement from phi = 0 [m] in joint coordinates. (3,)"""
        return np.array([np.interp(phi_rad, self.gh_phi, self.gh_table[:, k]) for k in range(3)])

    def _exo_q(self, q_active, passive):
        q = pin.neutral(self.exo)
        q[self.active_q] = q_active
        q[self.passive_q] = passive
        return q

    def _initial_arm(self, q_exo, q_active):
        """Kinematic guess: the humerus from the Eq. 5 GH through the upper cuff."""
        ex, ed = self.exo, self.exo_data
        pin.forwardKinematics(ex, ed, q_exo)
        pin.updateFramePlacements(ex, ed)
        cuff = ed.oMf[self.cuff_frames[0]]
        gh = np.zeros(3)
        for _ in range(3):
            u_h = _unit(cuff.translation - self.mirror * gh)
            gh = self.gh_displacement(math.atan2(math.hypot(u_h[0], u_h[1]), -u_h[2]))
        z_h = _unit(self.mirror * gh - cuff.translation)
        R_h = rotation_between(cuff.rotation[:, 2], z_h) @ cuff.rotation
        qa = pin.neutral(self.arm)
        qa[self.arm_gh_q] = gh
        qa[self.arm_quat_q] = pin.Quaternion(R_h).coeffs()
        qa[self.arm_elbow_q], qa[self.arm_elbow_q + 1] = q_active[3], q_active[4]
        return qa

    def _hang_forearm(self, qa):
        if self.strapped[1] < 0.5:
            pin.forwardKinematics(self.arm, self.arm_data, qa)
            R_h = self.arm_data.oMi[self.shoulder_jid].rotation
            qa[self.arm_elbow_q] = math.atan2(self.elbow_sign * R_h[2, 0], R_h[2, 2])
            qa[self.arm_elbow_q + 1] = 0.0

    def _evaluate(self, q_exo, q_arm, slip, axial_prev) -> "Evaluation":
        """Residual generalized forces of the unknowns, their stiffness, and what the terms need."""
        ex, ed, am, ad = self.exo, self.exo_data, self.arm, self.arm_data
        pin.computeJointJacobians(ex, ed, q_exo)
        pin.updateFramePlacements(ex, ed)
        pin.computeJointJacobians(am, ad, q_arm)
        pin.updateFramePlacements(am, ad)
        fp, av, pv = self.free_passive, self.arm_vars, self.passive_v[self.free_passive]
        n = len(fp) + len(av)
        r = np.zeros(n)
        K = np.zeros((n, n))
        W = np.zeros((2, 6))
        ev = Evaluation(r=r, K=K, W=W, J_exo=[None, None], J_rel=[None, None], K_cuff=[None, None],
                   slip=slip.copy(), axial=axial_prev.copy(), phi=0.0)
        zero = np.zeros(3)
        for c in range(2):
            J_e = pin.getFrameJacobian(ex, ed, self.cuff_frames[c], pin.LOCAL_WORLD_ALIGNED)
            ev.J_exo[c] = J_e
            if self.strapped[c] < 0.5:
                continue
            J_a = pin.getFrameJacobian(am, ad, self.strap_frames[c], pin.LOCAL_WORLD_ALIGNED)
            cuff, strap = ed.oMf[self.cuff_frames[c]], ad.oMf[self.strap_frames[c]]
            R = cuff.rotation
            f, t, ev.slip[c], ev.axial[c], _ = tissue_wrench(
                cuff.translation, R, strap.translation, strap.rotation, zero, zero, slip[c],
                axial_prev[c], self.tissue, c, self.slip_smoothing, self.slip_eps)
            W[c, :3], W[c, 3:] = f, t
            J_rel = np.concatenate([-J_e[:, pv], J_a[:, av]], axis=1)          # (6, n)
            k = self.k_local[c]
            Kc = np.zeros((6, 6))
            Kc[:3, :3] = (R * k[:3]) @ R.T
            Kc[3:, 3:] = (R * k[3:]) @ R.T
            r += J_rel.T @ W[c]
            K += J_rel.T @ (Kc @ J_rel)
            ev.J_rel[c], ev.K_cuff[c] = J_rel, Kc
        if len(fp):                 # passive joints: springs with preload and the exoskeleton's weight
            g_exo = pin.computeGeneralizedGravity(ex, ed, q_exo)
            d = q_exo[self.passive_q[fp]]
            r[:len(fp)] += spring_force(d, self.k_passive, self.pre_passive) - g_exo[pv]
            K[self.diag_passive, self.diag_passive] += self.k_passive
        R_h = ad.oMi[self.shoulder_jid].rotation          # shoulder girdle on the GH slides
        ev.phi = float(humeral_elevation_rad(R_h))
        r[self.gh_rows] += girdle_force(q_arm[self.arm_gh_q], self.gh_displacement(ev.phi), self.girdle_k)
        K[self.gh_rows, self.gh_rows] += self.girdle_k
        return ev

    def _solve(self, q_exo, ev: "Evaluation", extra=None):
        """Newton step (and the response to ``extra`` loads, (n,)) with the passive joints that rest on
        an end stop and are pushed into it held there (projected Newton on the active set)."""
        n = len(ev.r)
        held = self._at_stop(q_exo, ev.r)
        rhs = ev.r if extra is None else np.stack([ev.r, extra], axis=1)
        if held.any():
            idx = np.flatnonzero(~held)
            sol = np.zeros((n,) + rhs.shape[1:])
            sol[idx] = np.linalg.solve(ev.K[np.ix_(idx, idx)] + self._eps_eye(len(idx)), rhs[idx])
        else:
            sol = np.linalg.solve(ev.K + self._eps_eye(n), rhs)
        return (sol, None) if extra is None else (sol[:, 0], sol[:, 1])

    def _eps_eye(self, n):
        e = self._eyes.get(n)
        if e is None:
            e = self._eyes[n] = 1e-9 * np.eye(n)
        return e

    def _step(self, q_exo, q_arm, dx):
        """Apply a Newton step (at most 2 cm or 0.02 rad), projected on the passive joints' ranges."""
        big = float(np.abs(dx).max()) if len(dx) else 0.0
        if big > 0.02:
            dx = dx * (0.02 / big)
        fp = self.free_passive
        q_exo = q_exo.copy()
        if len(fp):
            qp = self.passive_q[fp]
            q_exo[qp] = np.minimum(np.maximum(q_exo[qp] + dx[:len(fp)], self.passive_lo[fp]), self.passive_hi[fp])
        v = np.zeros(self.arm.nv)
        v[self.arm_vars] = dx[len(fp):]
        q_arm = pin.integrate(self.arm, q_arm, v)
        self._hang_forearm(q_arm)
        return q_exo, q_arm

    def _at_stop(self, q_exo, r) -> np.ndarray:
        """Unknowns held by an end stop: passive joints at a range limit with the residual pushing out."""
        out = np.zeros(len(r), bool)
        fp = self.free_passive
        if len(fp):
            qp = q_exo[self.passive_q[fp]]
            out[:len(fp)] = (((qp <= self.passive_lo[fp] + 1e-9) & (r[:len(fp)] < 0))
                             | ((qp >= self.passive_hi[fp] - 1e-9) & (r[:len(fp)] > 0)))
        return out

    def _residual_norm(self, q_exo, ev) -> float:
        """Equilibrium residual [N, N*m], ignoring passive joints held by an end stop (it carries them)."""
        r = np.where(self._at_stop(q_exo, ev.r), 0.0, ev.r)
        return float(np.linalg.norm(r))

    def equilibrium(self, q_active, n_iter: int = 1, *, advance: bool = True, measured_d_m=None):
        """The relaxed-arm equilibrium at the measured angles, ``n_iter`` Newton evaluations from the
        previous solution (30 at least on the first call).  Returns ``(estimate, evaluation)``; the
        evaluation's wrenches belong to the estimate, the solution carried to the next call is one
        Newton step further.

        ``measured_d_m``: draw-wire readings of P1-P3 [m] (3,) when the device has them; released
        sliders then sit where they are measured instead of where the model puts them (slider
        friction leaves a wide band of positions in which a slider can rest).
        """
        q_active = np.asarray(q_active, float)
        measured = np.zeros(6, bool)
        passive0 = self._passive.copy()
        if measured_d_m is not None:
            measured[:3] = self.locked[:3] < 0.5
            passive0[:3] = np.where(measured[:3], np.asarray(measured_d_m, float), passive0[:3])
        if not np.array_equal(measured, self._measured):
            self._set_unknowns(measured)
        q_exo = self._exo_q(q_active, passive0)
        first = self._q_arm is None
        q_arm = self._initial_arm(q_exo, q_active) if first else self._q_arm.copy()
        self._hang_forearm(q_arm)
        n_iter = max(n_iter, 30) if first else max(n_iter, 1)
        for k in range(n_iter):
            ev = self._evaluate(q_exo, q_arm, self._slip, self._axial_prev)
            if k < n_iter - 1:
                q_exo, q_arm = self._step(q_exo, q_arm, self._solve(q_exo, ev)[0])
        est = Estimate(q_exo=q_exo, q_arm=q_arm, passive=q_exo[self.passive_q].copy(), phi_rad=ev.phi)
        ev.residual = self._residual_norm(q_exo, ev)
        # the arm's weight: the linear elastic response of the same system (one solve with the step)
        g = pin.computeGeneralizedGravity(self.arm, self.arm_data, q_arm)     # torques that would hold the arm
        load = np.concatenate([np.zeros(len(self.free_passive)), -g[self.arm_vars]])
        dx, dx_load = self._solve(q_exo, ev, load)
        ev.support = np.zeros((2, 6))
        for c in range(2):
            if self.strapped[c] > 0.5:
                ev.support[c] = -ev.K_cuff[c] @ (ev.J_rel[c] @ dx_load)
        if advance:
            nxt_exo, nxt_arm = self._step(q_exo, q_arm, dx)
            self._slip, self._axial_prev = ev.slip, ev.axial
            self._passive, self._q_arm = nxt_exo[self.passive_q].copy(), nxt_arm
        return est, ev


def _pinocchio_models(model: IdentifiedModel, workdir=None):
    """Pinocchio models of the exoskeleton and the arm from the identified MJCF (via files: the
    parser reads paths)."""
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        exo_xml, arm_xml = Path(tmp) / "exo.xml", Path(tmp) / "arm.xml"
        exo_xml.write_text(model.exo_mjcf)
        arm_xml.write_text(model.arm_mjcf)
        return pin.buildModelFromMJCF(str(exo_xml)), pin.buildModelFromMJCF(str(arm_xml))


@dataclasses.dataclass
class Evaluation:
    r: np.ndarray                  # residual generalized forces of the unknowns
    K: np.ndarray                  # their stiffness (Gauss-Newton: tissue J^T K J + springs + girdle)
    W: np.ndarray                  # (2, 6) tissue wrenches on the arm, world
    J_exo: list                    # cuff Jacobians of the exoskeleton (6, 11)
    J_rel: list                    # (6, n) Jacobians of the strap-minus-cuff motion
    K_cuff: list                   # (6, 6) tissue stiffness in world axes
    slip: np.ndarray
    axial: np.ndarray
    phi: float
    residual: float = 0.0
    support: np.ndarray | None = None      # (2, 6) wrenches that carry the arm's weight
