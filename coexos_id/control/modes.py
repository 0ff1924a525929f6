"""The paper's rehabilitation modes as control laws on top of the compensation (NumPy only).

``tau = law(k, q, w)`` every cycle, with ``g`` the soft-start gain from the safety layer and
``ff = gravity + arm_support * support + friction_gain * friction + misalignment_gain * misalignment``
(gains per mode from the device profile):

* ``passive``: the device moves a relaxed arm along the task: ``Kp (q_ref - q) + Kd (qd_ref - w) + g ff``
  (friction from the reference velocity);
* ``transparent`` (active): the participant moves, the device cancels its own weight and friction:
  ``g ff + (1 - g) hold``;
* ``assist`` (active, assist-as-needed): transparent plus part of the arm's weight, plus the passive
  PD scaled by ``assist_gain`` only beyond a tunnel of ``tunnel_rad`` around the reference;
* ``resistance``: transparent minus a viscous load ``B w`` the participant works against.

``hold`` is a PD to the pose at enabling; it carries the device while the gain ramps in.  Every
mode adds virtual end stops ``virtual_wall_rad`` inside the position limits (:meth:`ControlLaw.walls`).
"""

from __future__ import annotations

import math

import numpy as np

from coexos_id.control.compensation import Compensator
from coexos_id.control.profile import MODES, DeviceProfile

_REFERENCE_MODES = ("passive", "assist")
# The quasi-static model (equilibrium estimate, arm support, misalignment) is refreshed at this rate;
# in between, the exoskeleton's gravity and the friction are recomputed every cycle and the slowly
# varying support and misalignment torques are held (the pose moves ~2 mrad between refreshes at the
# task's speeds).  It keeps the per-cycle cost well under a 1 ms period.  The loop refreshes it
# after a cycle's RPDOs are out (:meth:`ControlLaw.refresh`), off the path from feedback to command;
# a law that nobody refreshes does it inline, at half that rate.
MODEL_UPDATE_HZ = 250.0


class ControlLaw:
    def __init__(self, profile: DeviceProfile, mode: str, compensator: Compensator, q_ref=None, qd_ref=None,
                 feedforward: bool = True, model_hz: float = MODEL_UPDATE_HZ):
        """``feedforward=False``: the same law without the model's feed-forward (the uncompensated
        baseline of the benchmarks: PD only in passive mode, zero torque in transparent mode)."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode in _REFERENCE_MODES and q_ref is None:
            raise ValueError(f"mode {mode!r} follows a reference trajectory; give q_ref")
        self.mode = mode
        self.feedforward = feedforward
        self.m = profile.modes[mode]
        self.comp = compensator
        self.kp = profile.array("kp_nm_per_rad")
        self.kd = profile.array("kd_nm_s_per_rad")
        w = profile.safety.virtual_wall_rad
        self.wall_lo = profile.array("position_min_rad") + w
        self.wall_hi = profile.array("position_max_rad") - w
        self.viscous = np.asarray(self.m.viscous_nm_s_per_rad, float)
        self.q_ref = None if q_ref is None else np.asarray(q_ref, float)
        self.qd_ref = None if q_ref is None else (np.zeros_like(self.q_ref) if qd_ref is None else np.asarray(qd_ref, float))
        self.q_hold = np.zeros(5)
        self.offset = np.zeros(5)
        self.blend_cycles = 1
        self.last_terms = None
        self.model_every = max(1, int(round(profile.bus.sync_hz / model_hz)))
        self._age = 0                          # law calls since the last full model evaluation
        self._w_ff = np.zeros(5)

    @property
    def length(self) -> int | None:
        """Cycles of the reference, if the mode has one."""
        return None if self.q_ref is None else len(self.q_ref)

    def start(self, q_now, blend_cycles: int, terms=None) -> None:
        """Enable at pose ``q_now``: hold it, and blend the reference's start onto it.  ``terms``:
        the model at ``q_now`` if already evaluated (the rest check's), so the first call need not."""
        self.q_hold = np.asarray(q_now, float).copy()
        if terms is not None and self.feedforward:
            self.last_terms, self._age = terms, 0
        if self.q_ref is not None:
            self.offset = self.q_hold - self.q_ref[0]
        self.blend_cycles = max(1, int(blend_cycles))

    def reference(self, k: int):
        """Reference at task cycle ``k`` (held at the end), the start offset faded out smoothly."""
        i = min(max(k, 0), len(self.q_ref) - 1)
        s = min(1.0, k / self.blend_cycles)
        fade = 1.0 - (10 * s**3 - 15 * s**4 + 6 * s**5)
        return self.q_ref[i] + fade * self.offset, (self.qd_ref[i] if k < len(self.q_ref) else np.zeros(5))

    def refresh(self, q, d_m=None) -> None:
        """The quasi-static model at this cycle's feedback ``q`` (and draw-wire lengths ``d_m``),
        when due (every ``model_every`` calls): the next calls use it, with gravity and friction
        recomputed at their own feedback.  The loop calls it after the cycle's RPDOs are out."""
        if self.feedforward and self.last_terms is not None and self._age >= self.model_every:
            self.last_terms = self.comp.terms(np.asarray(q, float), self._w_ff, measured_d_m=d_m)
            self._age = 0

    def hold(self, q, w) -> np.ndarray:
        return self.kp * (self.q_hold - q) - self.kd * w

    def walls(self, q, w) -> np.ndarray:
        """Virtual end stops: the joint's PD pushes back within ``virtual_wall_rad`` of a position
        limit (damping only while moving further in), so a participant cannot drive a joint into
        the limit that would trip the safety layer."""
        below, above = self.wall_lo - q, q - self.wall_hi
        tau = self.kp * (np.maximum(below, 0.0) - np.maximum(above, 0.0))
        damp = ((below > 0) & (w < 0)) | ((above > 0) & (w > 0))
        return tau - self.kd * w * damp

    def __call__(self, k: int, q, w, gain: float, d_m=None) -> np.ndarray:
        m = self.m
        q, w = np.asarray(q, float), np.asarray(w, float)
        if self.q_ref is not None:
            qr, qdr = self.reference(k)
        if self.feedforward:
            w_ff = qdr if self.mode == "passive" else w
            if self.last_terms is None or self._age >= 2 * self.model_every:   # nobody refreshes it
                t = self.comp.terms(q, w_ff, measured_d_m=d_m)
                self._age = 0
            else:
                t = self.comp.fast_terms(self.last_terms, q, w_ff)
            self._age += 1
            self.last_terms, self._w_ff = t, w_ff
            ff = (t.gravity_nm + m.arm_support * t.support_nm + m.friction_gain * t.friction_nm
                  + m.misalignment_gain * t.misalignment_nm)
        else:                                       # the uncompensated baseline: no model at all
            ff = np.zeros(5)
        if self.mode == "passive":
            return self.kp * (qr - q) + self.kd * (qdr - w) + gain * ff + self.walls(q, w)
        tau = ff
        if self.mode == "assist":
            e = qr - q
            outside = np.sign(e) * np.maximum(np.abs(e) - m.tunnel_rad, 0.0)
            beyond = np.abs(e) > m.tunnel_rad
            tau = tau + m.assist_gain * (self.kp * outside + self.kd * (qdr - w) * beyond)
        elif self.mode == "resistance":
            tau = tau - self.viscous * w
        return gain * tau + (1.0 - gain) * self.hold(q, w) + self.walls(q, w)


def start_pose_problem(q_now, q_ref0, tolerance_rad: float = 0.1) -> str | None:
    """Why the device may not start the task from ``q_now`` (too far from the reference's start)."""
    diff = np.abs(np.asarray(q_now) - np.asarray(q_ref0))
    if (diff > tolerance_rad).any():
        from coexos_id.model import names
        j = int(np.argmax(diff))
        return (f"{names.ACTIVE_JOINTS[j]} is {math.degrees(diff[j]):.1f} deg from the task's start pose "
                f"(at most {math.degrees(tolerance_rad):.1f} deg); move the device to the start pose first")
    return None
