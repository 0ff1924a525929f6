"""Segment lengths, masses and inertias of the arm from height and weight.

Source: P. de Leva, "Adjustments to Zatsiorsky-Seluyanov's segment inertia
parameters", J. Biomech. 29(9):1223-1230, 1996, Table 4.  Lengths are scaled
by stature relative to de Leva's reference subjects (male 1741 mm, female
1735 mm); masses are fractions of body mass; the centre of mass is a fraction
of the segment length from the proximal joint centre; radii of gyration are
fractions of the segment length about the sagittal (anterior-posterior),
transverse (medial-lateral) and longitudinal axes.  In the model's segment
frames the elbow flexes about body y, so body y is the medial-lateral axis and
body x the anterior-posterior one.

Segment endpoints (de Leva): upper arm = shoulder joint centre to elbow joint
centre; forearm = elbow joint centre to wrist joint centre; hand = wrist joint
centre to the third metacarpale.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# sex -> (reference stature [m], {segment: (length [m], mass fraction,
#          CoM fraction from proximal, r_sag, r_trans, r_long)})
DE_LEVA_1996 = {
    "male": (1.741, {
        "upper_arm": (0.2817, 0.0271, 0.5772, 0.285, 0.269, 0.158),
        "forearm": (0.2689, 0.0162, 0.4574, 0.276, 0.265, 0.121),
        "hand": (0.0862, 0.0061, 0.7900, 0.628, 0.513, 0.401),
    }),
    "female": (1.735, {
        "upper_arm": (0.2751, 0.0255, 0.5754, 0.278, 0.260, 0.148),
        "forearm": (0.2643, 0.0138, 0.4559, 0.261, 0.257, 0.094),
        "hand": (0.0780, 0.0056, 0.7474, 0.531, 0.454, 0.335),
    }),
}
SEGMENTS = ("upper_arm", "forearm", "hand")

# The paper's cohort (§3.1): 20 healthy participants, mean 177 cm / 72 kg.
REFERENCE_HEIGHT_M = 1.77
REFERENCE_WEIGHT_KG = 72.0
REFERENCE_SEX = "male"


@dataclasses.dataclass(frozen=True)
class Segment:
    """Rigid-body properties of one segment in its own frame (z along the segment, pointing distally)."""
    length_m: float
    mass_kg: float
    com_from_proximal_m: float
    # about the body axes: x = anterior-posterior, y = medial-lateral (the elbow's flexion axis), z = long axis
    inertia_kg_m2: tuple[float, float, float]


def arm_segments(height_m: float, weight_kg: float, sex: str = REFERENCE_SEX,
                 lengths_m: dict[str, float] | None = None) -> dict[str, Segment]:
    """Segments of one arm scaled from stature and body mass.

    ``lengths_m`` overrides measured segment lengths (the manifest's
    ``upper_arm_length_m`` ...); centre of mass and radii stay proportional to
    the length actually used.
    """
    if sex not in DE_LEVA_1996:
        raise ValueError(f"sex must be one of {sorted(DE_LEVA_1996)}, got {sex!r}")
    if not 1.0 <= height_m <= 2.3:
        raise ValueError(f"height {height_m} m is outside 1.0-2.3 m; give the stature in metres")
    if not 25.0 <= weight_kg <= 250.0:
        raise ValueError(f"weight {weight_kg} kg is outside 25-250 kg; give the body mass in kilograms")
    ref_height, table = DE_LEVA_1996[sex]
    out = {}
    for name in SEGMENTS:
        length, mass_frac, com_frac, r_sag, r_trans, r_long = table[name]
        length = (lengths_m or {}).get(name, length * height_m / ref_height)
        mass = mass_frac * weight_kg
        inertia = (mass * (r_sag * length) ** 2,     # about the sagittal (anterior-posterior) axis
                   mass * (r_trans * length) ** 2,   # about the transverse (medial-lateral) axis
                   mass * (r_long * length) ** 2)
        out[name] = Segment(float(length), float(mass), float(com_frac * length),
                            tuple(float(i) for i in inertia))
    return out


def reference_segments() -> dict[str, Segment]:
    """Segments of the paper's mean participant (177 cm, 72 kg, male table)."""
    return arm_segments(REFERENCE_HEIGHT_M, REFERENCE_WEIGHT_KG, REFERENCE_SEX)


def segments_table(segments: dict[str, Segment]) -> np.ndarray:
    """(3, 6) array [length, mass, com, Ixx, Iyy, Izz] per segment, for printing and tests."""
    return np.array([[s.length_m, s.mass_kg, s.com_from_proximal_m, *s.inertia_kg_m2]
                     for s in (segments[n] for n in SEGMENTS)])
