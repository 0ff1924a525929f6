"""The synthetic cohort's people and device: spreads around the defaults, and drawing from them.

Spreads (``SPREADS`` below; ``datasets/README.md`` has the table with sources).
Every spread is centred on ``params.default_params()`` for the participant's
stature, mass and sex; multiplicative spreads are log-normal (``sd`` of the
log), additive ones normal.  Values are clipped into the parameters' physical
bounds.  Anthropometrics: stature normal around 1.77 m (sd 0.065 m), body mass
from a log-normal BMI around the paper's mean (72 kg at 1.77 m, sd of the log
0.10) -- the paper's cohort of 20 healthy adults (§3.1).  The manifest
records what a lab would measure (stature, mass, segment lengths, l0, strap
positions) with the measurement errors of ``MeasurementError``.

These are the generator's truth distributions, not the fit's prior (``coexos_id.identify``), which
is a cohort fit's estimate.  Everything here is pure given a ``numpy.random.Generator``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import numpy as np

from coexos_id.data.schema import ParticipantInfo
from coexos_id.model import names
from coexos_id.model.anthropometry import REFERENCE_HEIGHT_M, REFERENCE_WEIGHT_KG


@dataclasses.dataclass(frozen=True)
class PopulationSpread:
    """Spread of one group of flat parameters around the defaults, in the generated population.

    ``kind``: ``"lognormal"`` (value * exp(N(0, sd))), ``"normal"`` (value +
    N(0, sd), in the parameter's SI unit) or ``"fixed"``.  ``pattern`` is a
    regular expression on the flat name; the first matching spread applies.
    """
    pattern: str
    kind: str
    sd: float
    why: str


_S = PopulationSpread          # the tables below: (pattern, kind, sd, why)

# Device: drawn once per cohort (one machine).
DEVICE_SPREADS = (
    _S(r"^sliders\.\w+\.stiffness_n_per_m$", "lognormal", 0.10, "spring-rate tolerance of stock springs, +-10 %"),
    _S(r"^sliders\.\w+\.preload_n$", "normal", 1.0, "assembly preload, +-1 N"),
    _S(r"^sliders\.\w+\.(coulomb_n|stribeck_n)$", "lognormal", 0.30,
       "linear-guide friction varies with preload and lubrication"),
    _S(r"^sliders\.\w+\.viscous_n_s_per_m$", "lognormal", 0.30, "lubricant viscosity"),
    _S(r"^drives\.\w+\.(coulomb_nm|stribeck_nm|viscous_nm_s_per_rad)$", "lognormal", 0.25,
       "harmonic-drive friction varies unit to unit"),
    _S(r"^drives\.\w+\.armature_kg_m2$", "fixed", 0.0, "datasheet rotor inertia (not identified)"),
    _S(r"^drives\.R2\.balance_r2_nm$", "lognormal", 0.15, "balance-spring setting"),
)
# Participant: drawn per person.  Tissue banks get a common factor per cuff
# (people differ in tissue stiffness) times a small factor per element.
PARTICIPANT_SPREADS = (
    _S(r"^tissue\.\w+\.hysteresis_\w+$", "lognormal", 0.15, "per element, on top of a per-cuff factor "
                                                             "(TISSUE_SCALE_SD)"),
    _S(r"^tissue\.\w+\.(elastic|viscous)_n(_s)?_per_m$", "lognormal", 0.30,
       "soft-tissue stiffness and damping differ between people"),
    _S(r"^tissue\.\w+\.radial_stiffness_n_per_m$", "lognormal", 0.20, "2.1-4.5 N/mm reported (DESIGN §4)"),
    _S(r"^tissue\.\w+\.(radial_damping|rotational_damping)_\w+$", "lognormal", 0.30, "tissue damping"),
    _S(r"^tissue\.\w+\.(torsion|tilt)_nm_per_rad$", "lognormal", 0.25, "0.03 N*m/deg reported (DESIGN §4)"),
    _S(r"^shoulder\.l0_m$", "lognormal", 0.05, "|SG| scales with stature (set below), +-5 % between people"),
    _S(r"^shoulder\.girdle_\w+$", "lognormal", 0.30, "shoulder-girdle stiffness and damping"),
    _S(r"^arm\.\w+_length_m$", "lognormal", 0.03, "segment length beyond stature scaling (de Leva: ~3 %)"),
    _S(r"^arm\.\w+_mass_kg$", "lognormal", 0.05, "segment mass beyond de Leva's fractions"),
    _S(r"^geometry\.d0_m$", "normal", 0.003, "lifting-column set-up of d0 = 30 mm, +-3 mm"),
    _S(r"^geometry\.\w+_strap_m$", "normal", 0.008, "strap placement, +-8 mm"),
)
SPREADS = DEVICE_SPREADS + PARTICIPANT_SPREADS
TISSUE_SCALE_SD = 0.30          # per-cuff common factor of the hysteresis bank (log sd)
HEIGHT_MEAN_M, HEIGHT_SD_M = REFERENCE_HEIGHT_M, 0.065
BMI_MEDIAN = REFERENCE_WEIGHT_KG / REFERENCE_HEIGHT_M ** 2
BMI_LOG_SD = 0.10
HEIGHT_RANGE_M = (1.55, 2.00)
FEMALE_HEIGHT_RATIO = 0.93      # typical female/male stature ratio, for mixed cohorts


@dataclasses.dataclass(frozen=True)
class MeasurementError:
    """Errors of what the lab measures and writes into the manifest (sd, SI)."""
    height_sd_m: float = 0.005
    weight_sd_kg: float = 0.3
    length_sd_m: float = 0.005      # segment lengths between bony landmarks, tape measure
    l0_sd_m: float = 0.005          # motion capture of the shoulder girdle (paper §3.1)
    setup_sd_m: float = 0.002       # d0 and strap positions

    @staticmethod
    def exact() -> MeasurementError:
        return MeasurementError(0.0, 0.0, 0.0, 0.0, 0.0)


def rng_for(seed: int, *key: int) -> np.random.Generator:
    """The generator of one purpose: ``SeedSequence(seed, spawn_key=key)`` (``coexos_id.data.cohort``)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


def spread_for(name: str, spreads) -> PopulationSpread | None:
    """The first spread of ``spreads`` whose pattern matches the flat name, or None."""
    for pr in spreads:
        if re.match(pr.pattern, name):
            return pr
    return None


def _perturb(values: dict[str, float], names_: list[str], spreads, rng: np.random.Generator) -> dict[str, float]:
    """Draw every name in ``names_`` (in order) from its spread around ``values``."""
    out = {}
    for n in names_:
        pr = spread_for(n, spreads)
        if pr is None:
            raise KeyError(f"no spread covers parameter {n!r}; add one to population.SPREADS")
        z = rng.standard_normal()          # always drawn, so adding a spread keeps the other draws
        v = values[n]
        if pr.kind == "lognormal":
            v = v * math.exp(pr.sd * z)
        elif pr.kind == "normal":
            v = v + pr.sd * z
        out[n] = v
    return out


def device_names() -> list[str]:
    """Flat names of the device's parameters (shared by all participants of a cohort)."""
    return list(_split_names()[0])


def participant_names() -> list[str]:
    """Flat names of a participant's parameters."""
    return list(_split_names()[1])


@functools.lru_cache(maxsize=1)
def _split_names() -> tuple[tuple[str, ...], tuple[str, ...]]:
    from coexos_id.model import params
    prefixes = tuple(f"{f.name}." for f in dataclasses.fields(params.DeviceParams))
    flat = params.flat_names()
    return tuple(n for n in flat if n.startswith(prefixes)), tuple(n for n in flat if not n.startswith(prefixes))


@functools.lru_cache(maxsize=1)
def _bounds() -> dict[str, tuple[float, float]]:
    from coexos_id.model import params
    return {n: (spec.lo, spec.hi) for n, spec in params.spec_table().items()}


def _clip_to_bounds(flat: dict[str, float]) -> dict[str, float]:
    lo_hi = _bounds()
    return {n: float(min(max(v, lo_hi[n][0]), lo_hi[n][1])) for n, v in flat.items()}


def draw_device(rng: np.random.Generator) -> dict[str, float]:
    """True device parameters {flat name: value} for one cohort."""
    from coexos_id.model import params
    base = params.to_flat(params.default_params())
    return _clip_to_bounds(_perturb(base, device_names(), DEVICE_SPREADS, rng))


@dataclasses.dataclass(frozen=True)
class DrawnParticipant:
    id: str
    sex: str
    side: str
    height_m: float                 # true
    weight_kg: float                # true
    parameters: dict[str, float]    # true participant parameters (flat names)
    info: ParticipantInfo           # what the lab measured (manifest)


def draw_participant(rng: np.random.Generator, pid: str, cfg) -> DrawnParticipant:
    """One participant: anthropometrics, true parameters and the measured values. Pure given ``rng``.

    ``cfg``: a ``cohort.CohortConfig`` (its ``female_fraction``, ``side`` and ``measurement``).
    """
    from coexos_id.model import params
    sex = "female" if rng.uniform() < cfg.female_fraction else "male"
    h_mean = HEIGHT_MEAN_M * (FEMALE_HEIGHT_RATIO if sex == "female" else 1.0)
    height = float(np.clip(rng.normal(h_mean, HEIGHT_SD_M), *HEIGHT_RANGE_M))
    bmi = BMI_MEDIAN * math.exp(BMI_LOG_SD * rng.standard_normal())
    weight = float(bmi * height ** 2)
    l0 = 0.18 * height / REFERENCE_HEIGHT_M            # paper: l0 = 180 mm at the mean stature
    base = params.to_flat(params.default_params(height, weight, sex, l0))
    tissue_scale = {c: math.exp(TISSUE_SCALE_SD * rng.standard_normal()) for c in names.CUFFS}
    for n in base:
        m = re.match(r"^tissue\.(\w+)\.hysteresis_", n)
        if m:
            base[n] *= tissue_scale[m.group(1)]
    true = _perturb(base, participant_names(), PARTICIPANT_SPREADS, rng)
    # the forearm strap sits at a fraction of the forearm: keep it on the drawn forearm
    true["geometry.forearm_strap_m"] += true["arm.forearm_length_m"] - base["arm.forearm_length_m"]
    true = _clip_to_bounds(true)
    me = cfg.measurement
    meas = lambda v, sd, nd: round(float(v + (rng.normal(0.0, sd) if sd > 0 else 0.0)), nd)
    info = ParticipantInfo(
        id=pid, side=cfg.side, sex=sex, height_m=meas(height, me.height_sd_m, 3),
        weight_kg=meas(weight, me.weight_sd_kg, 1), l0_m=meas(true["shoulder.l0_m"], me.l0_sd_m, 3),
        upper_arm_length_m=meas(true["arm.upper_arm_length_m"], me.length_sd_m, 3),
        forearm_length_m=meas(true["arm.forearm_length_m"], me.length_sd_m, 3),
        hand_length_m=meas(true["arm.hand_length_m"], me.length_sd_m, 3),
        d0_m=meas(true["geometry.d0_m"], me.setup_sd_m, 3),
        upper_arm_strap_m=meas(true["geometry.upper_arm_strap_m"], me.setup_sd_m, 3),
        forearm_strap_m=meas(true["geometry.forearm_strap_m"], me.setup_sd_m, 3))
    return DrawnParticipant(pid, sex, cfg.side, height, weight, true, info)


def participant_id(k: int) -> str:
    return f"P{k + 1:02d}"
