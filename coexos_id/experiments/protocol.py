"""The paper's experimental protocol (§4) as trial specifications and reference trajectories.

Experiments (paper §4; the arm is strapped with the arm hanging, phi = 0, then
elevated to 45 deg, where the passive joints start to move, and cycled
45 -> 120 -> 45 deg):

* I   only the upper arm strapped, P1 and P2 locked, P3 (and R_ua) free; 90 deg plane.
* II  only the upper arm strapped, every passive joint released; planes 0, 45, 90 deg.
* III upper arm and forearm strapped, every passive joint released; 90 deg plane, elbow angle alpha.
* IV  whole arm strapped, passive joints locked -- or released, for the comparison of the
      effective R2 torque -- and "unloaded" (nothing strapped); 90 deg plane, alpha = 180 deg.

The elevation profile is a minimum-jerk move between the way points at a given
mean angular speed (the paper does not state one; 15 deg/s is a typical
rehabilitation pace), with short holds at the turning points.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from coexos_id.model import names
from coexos_id.physics.forces import Condition

EXPERIMENTS = ("I", "II", "III", "IV")
ALL_LOCKED = names.PASSIVE_JOINTS


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    experiment: str = "I"
    plane_deg: float = 90.0
    elbow_deg: float = 180.0                  # alpha: 180 = extended
    locked: tuple[str, ...] = (names.P1, names.P2)
    strapped: tuple[str, ...] = ("upper_arm",)
    phi_start_deg: float = 45.0
    phi_peak_deg: float = 120.0
    speed_deg_s: float = 15.0
    hold_s: float = 1.0
    settle_s: float = 1.0                     # hold at phi = 0 before the first ramp

    def __post_init__(self):
        if self.experiment not in EXPERIMENTS:
            raise ValueError(f"experiment must be one of {EXPERIMENTS}, got {self.experiment!r}")
        bad = [j for j in self.locked if j not in names.PASSIVE_JOINTS]
        if bad:
            raise ValueError(f"cannot lock {bad}: passive joints are {names.PASSIVE_JOINTS}")
        bad = [c for c in self.strapped if c not in names.CUFFS]
        if bad:
            raise ValueError(f"unknown cuff(s) {bad}: cuffs are {names.CUFFS}")
        if not 0.0 < self.speed_deg_s <= 90.0:
            raise ValueError(f"speed_deg_s = {self.speed_deg_s} must be in (0, 90] deg/s")
        if not 0.0 <= self.phi_start_deg < self.phi_peak_deg <= 150.0:
            raise ValueError("need 0 <= phi_start_deg < phi_peak_deg <= 150")
        if not 30.0 <= self.elbow_deg <= 180.0:
            raise ValueError(f"elbow_deg = {self.elbow_deg}: alpha must be 30-180 deg (180 = extended)")

    @property
    def passive_released(self) -> bool:
        return not self.locked

    def condition(self) -> Condition:
        lock = np.array([1.0 if j in self.locked else 0.0 for j in names.PASSIVE_JOINTS])
        strapped = np.array([1.0 if c in self.strapped else 0.0 for c in names.CUFFS])
        return Condition(lock=lock, strapped=strapped)


def experiment(name: str, plane_deg: float | None = None, elbow_deg: float | None = None,
               released: bool | None = None, **kw) -> TrialSpec:
    """The paper's experiment ``name`` (I-IV) with its default conditions.

    ``released`` only applies to Experiment IV (default: locked, as in the paper).
    """
    if name == "I":
        spec = dict(locked=(names.P1, names.P2), strapped=("upper_arm",), plane_deg=90.0)
    elif name == "II":
        spec = dict(locked=(), strapped=("upper_arm",), plane_deg=90.0)
    elif name == "III":
        spec = dict(locked=(), strapped=names.CUFFS, plane_deg=90.0, elbow_deg=120.0)
    elif name == "IV":
        spec = dict(locked=() if released else ALL_LOCKED, strapped=names.CUFFS, plane_deg=90.0)
    else:
        raise ValueError(f"experiment must be one of {EXPERIMENTS}, got {name!r}")
    if released is not None and name != "IV":
        raise ValueError("released= applies to Experiment IV only (I locks P1/P2; II, III release all)")
    if plane_deg is not None:
        spec["plane_deg"] = plane_deg
    if elbow_deg is not None:
        spec["elbow_deg"] = elbow_deg
    spec.update(kw)
    return TrialSpec(experiment=name, **spec)


def experiment_iv_set(**kw) -> dict[str, TrialSpec]:
    """Experiment IV's three runs: ``unloaded`` (nothing strapped), ``locked`` and ``released``."""
    return {"unloaded": experiment("IV", strapped=(), **kw),
            "locked": experiment("IV", released=False, **kw),
            "released": experiment("IV", released=True, **kw)}


def min_jerk(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def min_jerk_rate(s):
    return 30 * s**2 - 60 * s**3 + 30 * s**4


def elevation_profile(spec: TrialSpec, dt: float):
    """Elevation phi(t) [rad], its rate [rad/s] and the phase of each sample.

    Phases: 0 settle at phi=0, 1 ramp to phi_start, 2 hold, 3 elevation, 4 hold at the peak, 5 descent, 6 hold.
    """
    a, b = math.radians(spec.phi_start_deg), math.radians(spec.phi_peak_deg)
    w = math.radians(spec.speed_deg_s)
    segments = [(spec.settle_s, 0.0, 0.0), (a / w, 0.0, a), (spec.hold_s, a, a),
                (abs(b - a) / w, a, b), (spec.hold_s / 2, b, b), (abs(b - a) / w, b, a), (spec.hold_s, a, a)]
    phis, rates, phases = [], [], []
    for k, (dur, x0, x1) in enumerate(segments):
        n = max(int(round(dur / dt)), 1)
        s = np.arange(n) / n
        phis.append(x0 + (x1 - x0) * min_jerk(s))
        rates.append((x1 - x0) / dur * min_jerk_rate(s) if dur > 0 else np.zeros(n))
        phases.append(np.full(n, k))
    return np.concatenate(phis), np.concatenate(rates), np.concatenate(phases)


def reference(spec: TrialSpec, dt: float):
    """Reference of the five active joints at the simulation rate.

    Returns ``(q_ref (T, 5) [rad], qd_ref (T, 5) [rad/s], phase (T,))``: R1 = plane,
    R2 = elevation, R3 = 0, R4 = 180 deg - alpha (flexion), R5 = 0.  Any other trial (a session's,
    ``session_plan.SessionTrial``) gives its own ``reference(dt)``.
    """
    if not isinstance(spec, TrialSpec):
        return spec.reference(dt)
    phi, rate, phase = elevation_profile(spec, dt)
    q = np.zeros((phi.size, 5))
    qd = np.zeros_like(q)
    q[:, 0] = math.radians(spec.plane_deg)
    q[:, 1], qd[:, 1] = phi, rate
    q[:, 3] = math.radians(180.0 - spec.elbow_deg)
    return q, qd, phase
