"""The controller's own check of a task before it starts: may the device run this reference?

:func:`task_problems` samples a trial's reference (``protocol.reference``: a paper trial or a
session's) at the profile's control period and lists, in plain words, every joint where it

* leaves the virtual walls (``position_min_rad + virtual_wall_rad`` .. ``position_max_rad -
  virtual_wall_rad``: ``modes.ControlLaw.walls`` would push back against the task);
* moves faster than the drive's ``velocity_limit_rad_s`` or the profile's comfort limit
  ``[task] speed_max_deg_s`` (``task_limits``), whichever is lower;
* accelerates faster than ``[task] acceleration_max_deg_s2``;
* needs more torque than ``[task] torque_fraction`` x ``torque_limit_nm``: the feed-forward the
  mode commands on the reference (``compensation.Compensator``: gravity, arm support, friction at
  the reference speed, misalignment, with the mode's gains), sampled every
  :data:`TORQUE_SAMPLE_S` and every :data:`TORQUE_SAMPLE_RAD` of travel.  On the reference the
  PD's part is zero; ``kd x reference speed`` (what the PD would command with the joint standing
  still) is not added: for R2 on the paper's own protocol it is 80 N*m*s/rad x 0.49 rad/s = 39 N*m,
  above the 35 N*m limit by itself.  The headroom the fraction leaves is for tracking errors, the
  arm's inertia (the feed-forward is quasi-static) and model error.

Each problem names the joint, the time in the trial [s] and the limit.  NumPy and Pinocchio only
(the Compensator is built from an ``IdentifiedModel`` without JAX; from ``Params``, through it).
"""

from __future__ import annotations

import math

import numpy as np

from coexos_id.control.profile import DeviceProfile, ProfileError
from coexos_id.model import names

TORQUE_SAMPLE_S = 0.1       # the model's feed-forward is evaluated this often along the reference,
TORQUE_SAMPLE_RAD = math.radians(1.0)   # and whenever a joint has moved this far (the tissue's hysteresis
                                        # state is carried from pose to pose: it needs small steps)
_EPS = 1e-9


class TaskError(ProfileError):
    """A task beyond the device profile's limits (a ProfileError: the command line reports it as one)."""


def task_problems(profile: DeviceProfile, trial, p=None, *, side: str = "right", sex: str = "male",
                  mode: str = "passive", duration_s: float | None = None) -> list[str]:
    """Every reason the device may not run ``trial``'s reference (empty: it may).

    ``trial``: anything ``protocol.reference`` takes (``protocol.TrialSpec``,
    ``session_plan.SessionTrial``); ``p``: the controller's model (``Params`` or
    ``identified.IdentifiedModel``; None: the default parameters); ``mode``: whose feed-forward
    gains (passive or assist); ``duration_s``: check only the reference's first seconds (a run
    phase shorter than the task; None: all of it).
    """
    from coexos_id.experiments import protocol
    dt = profile.bus.period_s
    q, qd, _ = protocol.reference(trial, dt)
    if duration_s is not None:
        n = max(1, min(len(q), int(round(duration_s / dt)) + 1))
        q, qd = q[:n], qd[:n]
    t = np.arange(len(q)) * dt
    out = position_problems(profile, t, q) + speed_problems(profile, t, qd)
    out += acceleration_problems(profile, t, np.gradient(qd, dt, axis=0) if len(qd) > 1 else np.zeros_like(qd))
    out += torque_problems(profile, trial, t, q, qd, p, side=side, sex=sex, mode=mode)
    return out


def position_problems(profile: DeviceProfile, t, q) -> list[str]:
    """Reference poses beyond the virtual walls, per joint: the first crossing and the extreme."""
    w = profile.safety.virtual_wall_rad
    out = []
    for j, jp in enumerate(profile.joints):
        lo, hi = jp.position_min_rad + w, jp.position_max_rad - w
        for bad, extreme, wall, key in ((q[:, j] < lo - _EPS, q[:, j].min(), lo, "position_min_rad"),
                                        (q[:, j] > hi + _EPS, q[:, j].max(), hi, "position_max_rad")):
            if bad.any():
                k = int(np.argmax(bad))
                out.append(f"{jp.name} goes to {math.degrees(extreme):.1f} deg, beyond its virtual wall at "
                           f"{math.degrees(wall):.1f} deg from t = {t[k]:.2f} s (joints.{jp.name} {key} = "
                           f"{getattr(jp, key):g} rad, [safety] virtual_wall_rad = {w:g} rad)")
    return out


def speed_problems(profile: DeviceProfile, t, qd) -> list[str]:
    comfort = math.radians(profile.task.speed_max_deg_s)
    out = []
    for j, jp in enumerate(profile.joints):
        limit = min(jp.velocity_limit_rad_s, comfort)
        what = (f"joints.{jp.name} velocity_limit_rad_s = {jp.velocity_limit_rad_s:g} rad/s"
                if jp.velocity_limit_rad_s < comfort else f"[task] speed_max_deg_s = {profile.task.speed_max_deg_s:g}")
        k = int(np.argmax(np.abs(qd[:, j])))
        if abs(qd[k, j]) > limit + _EPS:
            out.append(f"{jp.name} moves at {math.degrees(abs(qd[k, j])):.1f} deg/s at t = {t[k]:.2f} s, faster "
                       f"than {math.degrees(limit):.1f} deg/s ({what}); slow that move down")
    return out


def acceleration_problems(profile: DeviceProfile, t, qdd) -> list[str]:
    limit_deg = profile.task.acceleration_max_deg_s2
    out = []
    for j, jp in enumerate(profile.joints):
        k = int(np.argmax(np.abs(qdd[:, j])))
        if math.degrees(abs(qdd[k, j])) > limit_deg + _EPS:
            out.append(f"{jp.name} accelerates at {math.degrees(abs(qdd[k, j])):.0f} deg/s^2 at t = {t[k]:.2f} s, "
                       f"more than [task] acceleration_max_deg_s2 = {limit_deg:g}; make that move slower or longer")
    return out


def torque_problems(profile: DeviceProfile, trial, t, q, qd, p=None, *, side="right", sex="male",
                    mode="passive") -> list[str]:
    """The mode's feed-forward at reference poses every :data:`TORQUE_SAMPLE_S` against
    ``torque_fraction x torque_limit_nm``; the largest excess per joint."""
    idx = sample_indices(t, q)
    ff = feedforward_along(profile, trial, q[idx], qd[idx], p, side=side, sex=sex, mode=mode)
    ts = t[idx]
    frac = profile.task.torque_fraction
    limit = frac * profile.array("torque_limit_nm")
    out = []
    for j, name in enumerate(names.ACTIVE_JOINTS):
        k = int(np.argmax(np.abs(ff[:, j]) - limit[j]))
        if abs(ff[k, j]) > limit[j] + _EPS:
            out.append(f"{name} needs {abs(ff[k, j]):.1f} N*m at t = {ts[k]:.2f} s (the model's feed-forward on the "
                       f"reference), more than {limit[j]:.1f} N*m = [task] torque_fraction {frac:g} x joints.{name} "
                       f"torque_limit_nm {profile.joints[j].torque_limit_nm:g}")
    return out


def sample_indices(t, q) -> np.ndarray:
    """Samples of the reference the model is evaluated at: every :data:`TORQUE_SAMPLE_S`, and whenever a
    joint has moved :data:`TORQUE_SAMPLE_RAD` since the last one."""
    out, t_last, q_last = [0], t[0], q[0]
    for k in range(1, len(t)):
        if t[k] - t_last >= TORQUE_SAMPLE_S - _EPS or np.abs(q[k] - q_last).max() >= TORQUE_SAMPLE_RAD:
            out.append(k)
            t_last, q_last = t[k], q[k]
    return np.asarray(out, int)


def feedforward_along(profile: DeviceProfile, trial, q, qd, p=None, *, side="right", sex="male",
                      mode="passive") -> np.ndarray:
    """The mode's feed-forward torques [N*m] (n, 5) at the poses ``q`` (n, 5) moving at ``qd``, for the
    trial's condition (the equilibrium carried from one pose to the next, as the loop does)."""
    from coexos_id.control.compensation import Compensator
    if p is None:
        from coexos_id.model import params as params_lib
        p = params_lib.default_params()
    cond = trial.condition()
    comp = Compensator(p, side=side, sex=sex, locked=np.asarray(cond.lock), strapped=np.asarray(cond.strapped))
    m = profile.modes[mode]
    out = np.zeros((len(q), 5))
    for k in range(len(q)):
        tt = comp.terms(q[k], qd[k], n_iter=40 if k == 0 else 5)
        out[k] = (tt.gravity_nm + m.arm_support * tt.support_nm + m.friction_gain * tt.friction_nm
                  + m.misalignment_gain * tt.misalignment_nm)
    return out
