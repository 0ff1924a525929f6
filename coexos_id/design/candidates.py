"""The building blocks a session is chosen from: short trials the controller's passive mode can run.

Every candidate starts at rest with the arm hanging (phi = 0, where the cuffs are strapped), rises
to the working range and makes one kind of movement under one condition:

* ``cycle``: the paper's elevation cycle (to 45 deg, up to the peak, back), at 15 or 30 deg/s mean
  speed -- what moves the sliders and the cuff along the segment (elastic, hysteresis, viscous);
* ``rotation``: humeral rotation (R3) +-30 deg with the arm elevated -- the cuff's torsion and
  rotational damping, which no paper trial moves;
* ``plane``: horizontal ab/adduction (R1) with the arm elevated -- radial stiffness and tilt;
* ``elbow``: elbow flexion to 90 deg and back (forearm strapped) -- the forearm cuff;
* ``pronation``: forearm pronation (R5) +-30 deg (forearm strapped);
* ``wiggle``: six small elevation cycles (+-2.5 deg) at the top -- many reversals of about a
  millimetre of the cuff's tissue, where the hysteresis bank's small slip elements take their turns;
* ``twist``: four small humeral-rotation cycles (+-10 deg) -- the cuff's rotational damping.

Conditions are the paper's four (I: upper arm strapped, P1/P2 locked; II: upper arm, all released;
III: both cuffs, all released; IV: both cuffs, all locked).  Mean speeds stay at or below 30 deg/s
(a minimum-jerk move peaks at 1.875 times its mean speed; faster ramps make the drives' reference,
rebuilt from measured angles, lag: fit/README.md, "Sensor errors").
"""

from __future__ import annotations

import itertools

from coexos_id.experiments.session_plan import Move, Pose, SessionTrial
from coexos_id.model import names

CONDITIONS = {
    "I": ((names.P1, names.P2), ("upper_arm",)),
    "II": ((), ("upper_arm",)),
    "III": ((), names.CUFFS),
    "IV": (names.PASSIVE_JOINTS, names.CUFFS),
}
SETTLE_S = 0.5
HOLD_S = 0.3


def _rise(elevation_deg: float, speed: float) -> list[Move]:
    return [Move((("elevation_deg", 45.0),), speed, HOLD_S), Move((("elevation_deg", elevation_deg),), speed, HOLD_S)]


def _moves(kind: str, speed: float, peak: float) -> list[Move]:
    if kind == "cycle":
        return _rise(peak, speed) + [Move((("elevation_deg", 45.0),), speed, HOLD_S)]
    if kind == "rotation":
        return _rise(peak, speed) + [Move((("rotation_deg", a),), speed, HOLD_S) for a in (30.0, -30.0, 0.0)]
    if kind == "plane":
        return _rise(peak, speed) + [Move((("plane_deg", a),), speed, HOLD_S) for a in (45.0, 90.0)]
    if kind == "elbow":
        return _rise(peak, speed) + [Move((("elbow_deg", a),), speed, HOLD_S) for a in (90.0, 180.0)]
    if kind == "wiggle":
        return _rise(peak, speed) + [Move((("elevation_deg", peak + a),), WIGGLE_SPEED_DEG_S, 0.0)
                                     for a in (WIGGLE_DEG, -WIGGLE_DEG) * WIGGLE_CYCLES] + [
            Move((("elevation_deg", peak),), WIGGLE_SPEED_DEG_S, HOLD_S)]
    if kind == "twist":
        return _rise(peak, speed) + [Move((("rotation_deg", a),), TWIST_SPEED_DEG_S, 0.0)
                                     for a in (TWIST_DEG, -TWIST_DEG) * TWIST_CYCLES] + [
            Move((("rotation_deg", 0.0),), TWIST_SPEED_DEG_S, HOLD_S)]
    if kind == "pronation":
        return _rise(peak, speed) + [Move((("pronation_deg", a),), speed, HOLD_S) for a in (30.0, -30.0, 0.0)]
    raise ValueError(f"unknown block {kind!r}")


KINDS = ("cycle", "rotation", "plane", "elbow", "pronation", "wiggle", "twist")
# Small reversals: the cuff's tissue slides about a millimetre, where the small slip elements of the
# hysteresis bank (0.5-2 mm) take their turns; many reversals in a few seconds.  Their speeds keep a
# minimum-jerk swing's peak acceleration (5.77 x speed^2 / amplitude) under the device profile's
# comfort limit of 200 deg/s^2 (controller/coexos.toml, [task]) from the first half swing on.
WIGGLE_DEG, WIGGLE_CYCLES, WIGGLE_SPEED_DEG_S = 2.5, 6, 9.0
TWIST_DEG, TWIST_CYCLES, TWIST_SPEED_DEG_S = 10.0, 4, 18.0
FOREARM_KINDS = ("elbow", "pronation")


def library(speeds=(15.0, 30.0), peaks=(90.0, 120.0), conditions=tuple(CONDITIONS), kinds=KINDS,
            plane_deg: float = 90.0, elbow_deg: float = 180.0) -> list[SessionTrial]:
    """Every candidate trial of the blocks above (ids name the block: ``III-rotation-30-90``).

    Elevation cycles come at every speed and peak; the other blocks at the fastest speed and the
    lowest peak only (their information is in the movement of their own joint, not in the rise)."""
    out = []
    for cond, kind in itertools.product(conditions, kinds):
        locked, strapped = CONDITIONS[cond]
        if kind in FOREARM_KINDS and "forearm" not in strapped:
            continue
        grid = itertools.product(speeds, peaks) if kind == "cycle" else [(max(speeds), min(peaks))]
        for speed, peak in grid:
            out.append(SessionTrial(f"{cond}-{kind}-{speed:g}-{peak:g}", locked, strapped,
                                    Pose(plane_deg=plane_deg, elbow_deg=elbow_deg),
                                    tuple(_moves(kind, speed, peak)), SETTLE_S))
    return out
