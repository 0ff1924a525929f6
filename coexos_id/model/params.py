"""Parameter sets: frozen pytree dataclasses with units in the field names.

A :class:`Params` is the whole physical description that the simulation needs
beyond the MJCF topology: the exoskeleton's springs and friction (shared by
every participant), and the participant's tissue, shoulder girdle, arm and
strap geometry.  Every leaf is a ``jax.Array`` so a ``Params`` can be vmapped,
differentiated and sharded.

Three things live here and nowhere else:

* the *bounds* of every quantity (``_SPECS``, read through :func:`spec_table`), used to
  reject impossible files and by the optimiser's transforms (``coexos_id.identify``);
* the *flat names* (``sliders.P3.stiffness_n_per_m``) used in every JSON file
  the package writes (truth, fit results, sweeps);
* the *units*, derived from the field-name suffix by :func:`unit_of`.

The parameter file (JSON: ``save``, ``load``) is :mod:`coexos_id.model.paramfile`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from coexos_id.model import names
from coexos_id.model.anthropometry import (
    REFERENCE_HEIGHT_M,
    REFERENCE_WEIGHT_KG,
    arm_segments,
)
from coexos_id.model.kinematics import D0_MM, L0_MM, L2_MM
from coexos_id.model.units import unit_of
from coexos_id.physics.forcelaws import HYSTERESIS_THRESHOLDS_M
from coexos_id.pytree import frozen_pytree

FORMAT = "coexos-id/params"
FORMAT_VERSION = 1

# Fixed slip thresholds of the tissue's Maxwell-slip bank (forcelaws.HYSTERESIS_THRESHOLDS_M): geometric
# from 0.5 mm to 16 mm, covering skin shear (sub-mm) to strap slippage (cm).
N_HYSTERESIS = len(HYSTERESIS_THRESHOLDS_M)


@frozen_pytree
class SliderParams:
    """Passive sliders P1-P4 (arrays (4,), order ``names.SLIDERS``).

    Spring force ``-(stiffness * q + preload)``; friction ``-(coulomb + stribeck *
    exp(-(v/v_s)^2)) tanh(v/v_eps) - viscous * v``.
    """
    stiffness_n_per_m: jax.Array
    preload_n: jax.Array
    coulomb_n: jax.Array
    stribeck_n: jax.Array
    viscous_n_s_per_m: jax.Array


@frozen_pytree
class DriveParams:
    """Active drives R1-R5 (arrays (5,), order ``names.ACTIVE_JOINTS``), on the output side."""
    coulomb_nm: jax.Array
    stribeck_nm: jax.Array             # breakaway excess over Coulomb
    viscous_nm_s_per_rad: jax.Array
    armature_kg_m2: jax.Array          # rotor + wave generator inertia reflected through the gear
    balance_r2_nm: jax.Array           # scalar: R2 balance-spring torque at 90 deg, `balance * sin(q_R2)`


@frozen_pytree
class TissueParams:
    """Soft tissue under the straps, per cuff (order ``names.CUFFS``).

    Along the segment: a Maxwell-slip bank (weights (2, N) on the fixed
    thresholds above) + an elastic and a viscous term.  Across it: a linear
    spring-damper.  Rotation: torsion about the segment axis and tilt about the
    two others.
    """
    hysteresis_n_per_m: jax.Array          # (2, N_HYSTERESIS), non-negative
    elastic_n_per_m: jax.Array             # (2,)
    viscous_n_s_per_m: jax.Array           # (2,)
    radial_stiffness_n_per_m: jax.Array    # (2,)
    radial_damping_n_s_per_m: jax.Array    # (2,)
    torsion_nm_per_rad: jax.Array          # (2,)
    tilt_nm_per_rad: jax.Array             # (2,)
    rotational_damping_nm_s_per_rad: jax.Array  # (2,)


@frozen_pytree
class ShoulderParams:
    """GH kinematics (Eq. 5) and the girdle that drives the GH towards it (scalars)."""
    l0_m: jax.Array
    girdle_stiffness_n_per_m: jax.Array
    girdle_damping_n_s_per_m: jax.Array


@frozen_pytree
class ArmParams:
    """Participant's arm segments (scalars); inertias follow de Leva's radii of gyration."""
    upper_arm_length_m: jax.Array
    forearm_length_m: jax.Array
    hand_length_m: jax.Array
    upper_arm_mass_kg: jax.Array
    forearm_mass_kg: jax.Array
    hand_mass_kg: jax.Array


@frozen_pytree
class GeometryParams:
    """Strap placement and the exoskeleton's offset from the GH (Table 4; scalars)."""
    d0_m: jax.Array                  # R2 centre above the GH at phi = 0
    upper_arm_strap_m: jax.Array     # l2: GH centre to the upper-arm strap
    forearm_strap_m: jax.Array       # elbow centre to the forearm strap


@frozen_pytree
class DeviceParams:
    """Everything that belongs to the machine: shared by all participants of a cohort."""
    sliders: SliderParams
    drives: DriveParams


@frozen_pytree
class ParticipantParams:
    """Everything that belongs to one participant."""
    tissue: TissueParams
    shoulder: ShoulderParams
    arm: ArmParams
    geometry: GeometryParams


@frozen_pytree
class Params:
    device: DeviceParams
    participant: ParticipantParams


@dataclasses.dataclass(frozen=True)
class Spec:
    """Physical bounds [lo, hi] of a quantity and a typical scale for the optimiser."""
    lo: float
    hi: float
    scale: float


# group path -> field -> Spec.  Bounds are physical plausibility, not priors.
_SPECS: dict[str, dict[str, Spec]] = {
    "device.sliders": {
        "stiffness_n_per_m": Spec(0.0, 2e4, 500.0),
        "preload_n": Spec(-200.0, 200.0, 10.0),
        "coulomb_n": Spec(0.0, 100.0, 2.0),
        "stribeck_n": Spec(0.0, 100.0, 1.0),
        "viscous_n_s_per_m": Spec(0.0, 2e3, 20.0),
    },
    "device.drives": {
        "coulomb_nm": Spec(0.0, 50.0, 1.0),
        "stribeck_nm": Spec(0.0, 50.0, 0.5),
        "viscous_nm_s_per_rad": Spec(0.0, 200.0, 2.0),
        "armature_kg_m2": Spec(0.0, 20.0, 0.5),
        "balance_r2_nm": Spec(0.0, 100.0, 5.0),
    },
    "participant.tissue": {
        "hysteresis_n_per_m": Spec(0.0, 2e4, 200.0),
        "elastic_n_per_m": Spec(0.0, 2e4, 300.0),
        "viscous_n_s_per_m": Spec(0.0, 500.0, 10.0),
        "radial_stiffness_n_per_m": Spec(100.0, 2e4, 3000.0),
        "radial_damping_n_s_per_m": Spec(0.0, 500.0, 20.0),
        "torsion_nm_per_rad": Spec(0.0, 50.0, 1.7),
        "tilt_nm_per_rad": Spec(0.0, 200.0, 5.0),
        "rotational_damping_nm_s_per_rad": Spec(0.0, 10.0, 0.05),
    },
    "participant.shoulder": {
        "l0_m": Spec(0.10, 0.30, 0.18),
        "girdle_stiffness_n_per_m": Spec(1e3, 1e5, 2e4),
        "girdle_damping_n_s_per_m": Spec(0.0, 2e3, 200.0),
    },
    "participant.arm": {
        "upper_arm_length_m": Spec(0.15, 0.45, 0.28),
        "forearm_length_m": Spec(0.15, 0.40, 0.27),
        "hand_length_m": Spec(0.04, 0.15, 0.09),
        "upper_arm_mass_kg": Spec(0.5, 6.0, 2.0),
        "forearm_mass_kg": Spec(0.3, 4.0, 1.2),
        "hand_mass_kg": Spec(0.1, 1.5, 0.45),
    },
    "participant.geometry": {
        "d0_m": Spec(-0.05, 0.10, 0.03),
        "upper_arm_strap_m": Spec(0.05, 0.30, 0.15),
        "forearm_strap_m": Spec(0.05, 0.30, 0.16),
    },
}

# Element labels of each array field, in order; scalars have none.
_LABELS: dict[str, tuple[str, ...]] = {
    "device.sliders": names.SLIDERS,
    "device.drives": names.ACTIVE_JOINTS,
    "participant.tissue": names.CUFFS,
}


def _groups(p: Params) -> Iterator[tuple[str, Any]]:
    for gpath in _SPECS:
        obj = p
        for part in gpath.split("."):
            obj = getattr(obj, part)
        yield gpath, obj


def _element_names(gpath: str, field: str, shape: tuple[int, ...]) -> list[tuple[str, tuple]]:
    """Flat names of every scalar of one field, with the index each maps to."""
    short = gpath.split(".")[-1]
    labels = _LABELS.get(gpath)
    if field == "balance_r2_nm":
        return [(f"{short}.R2.{field}", ())]
    if not shape:
        return [(f"{short}.{field}", ())]
    out = []
    for idx in np.ndindex(*shape):
        label = labels[idx[0]] if labels else str(idx[0])
        if len(idx) == 1:
            out.append((f"{short}.{label}.{field}", idx))
        else:  # hysteresis bank: name the element by its threshold
            thr_um = HYSTERESIS_THRESHOLDS_M[idx[1]] * 1e6
            base = field[: -len("_n_per_m")]
            out.append((f"{short}.{label}.{base}_{thr_um:.0f}um_n_per_m", idx))
    return out


def flat_names(p: Params | None = None) -> list[str]:
    """Every flat parameter name, in a fixed order."""
    p = default_params() if p is None else p
    return [n for n, _, _, _ in _flat_entries(p)]


def _index_map(p: Params) -> dict[str, tuple[str, str, tuple]]:
    """Flat name -> (group, field, index), from shapes only (works on traced parameter sets)."""
    out = {}
    for gpath, group in _groups(p):
        for field in _SPECS[gpath]:
            for name, idx in _element_names(gpath, field, np.shape(getattr(group, field))):
                out[name] = (gpath, field, idx)
    return out


def _flat_entries(p: Params):
    for gpath, group in _groups(p):
        for field, spec in _SPECS[gpath].items():
            arr = np.asarray(getattr(group, field))
            for name, idx in _element_names(gpath, field, arr.shape):
                yield name, (gpath, field, idx), spec, float(arr[idx])


def to_flat(p: Params) -> dict[str, float]:
    """Params -> {flat name: value in SI}."""
    return {n: v for n, _, _, v in _flat_entries(p)}


def from_flat(values: dict[str, float], base: Params | None = None, source: str = "parameters") -> Params:
    """{flat name: value} -> Params, on top of ``base`` (default parameters).

    Unknown names raise; names absent from ``values`` keep the base value.
    """
    base = default_params() if base is None else base
    entries = list(_flat_entries(base))
    known = {n for n, *_ in entries}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ParameterError(f"{source}: unknown parameter(s) {unknown}; known names are listed by "
                             f"`coexos-id params --list`")
    arrays: dict[tuple[str, str], np.ndarray] = {}
    for name, (gpath, field, idx), spec, value in entries:
        arr = arrays.setdefault((gpath, field), np.array(
            getattr(dict(_groups(base))[gpath], field), dtype=float, copy=True))
        if name in values:
            arr[idx] = values[name]
    return _rebuild(base, arrays)


def with_values(base: Params, names_: list[str] | tuple[str, ...], values, xp=jnp) -> Params:
    """``base`` with the scalars ``names_`` set to ``values``: traceable (jit, grad, vmap) with
    ``xp=jax.numpy``; NumPy leaves and no JAX call with ``xp=numpy`` (the native engine's lanes)."""
    where = _index_map(base)
    unknown = [n for n in names_ if n not in where]
    if unknown:
        raise ParameterError(f"unknown parameter(s) {unknown}")
    groups, arrays = dict(_groups(base)), {}
    for k, n in enumerate(names_):
        gpath, field, idx = where[n]
        arr = arrays.get((gpath, field), xp.array(getattr(groups[gpath], field), dtype=None if xp is jnp else float))
        if xp is np:
            arr[idx] = values[k]
        arrays[(gpath, field)] = arr if xp is np else (arr.at[idx].set(values[k]) if idx else values[k] + 0 * arr)
    return _rebuild(base, arrays, xp)


def bounds(name: str) -> tuple[float, float]:
    """Physical range [lo, hi] of one flat parameter name, in SI."""
    (spec,) = specs_of([name])
    return spec.lo, spec.hi


def specs_of(names_: list[str] | tuple[str, ...], base: Params | None = None) -> list[Spec]:
    """Physical bounds and scale of each flat name, in order."""
    specs = {n: spec for n, _, spec, _ in _flat_entries(default_params() if base is None else base)}
    unknown = [n for n in names_ if n not in specs]
    if unknown:
        raise ParameterError(f"unknown parameter(s) {unknown}; see `coexos-id params --list`")
    return [specs[n] for n in names_]


def spec_table(p: Params | None = None) -> dict[str, Spec]:
    """Flat name -> :class:`Spec` (physical bounds and scale) of every scalar, in flat-name order."""
    return {n: spec for n, _, spec, _ in _flat_entries(default_params() if p is None else p)}


def _rebuild(base: Params, arrays: dict[tuple[str, str], np.ndarray], xp=jnp) -> Params:
    groups = dict(_groups(base))
    new_groups = {g: dataclasses.replace(obj, **{f: xp.asarray(a) for (gp, f), a in arrays.items() if gp == g})
                  for g, obj in groups.items()}
    return Params(
        device=DeviceParams(new_groups["device.sliders"], new_groups["device.drives"]),
        participant=ParticipantParams(new_groups["participant.tissue"], new_groups["participant.shoulder"],
                                      new_groups["participant.arm"], new_groups["participant.geometry"]))


class ParameterError(ValueError):
    """A parameter file or set that cannot be used; the message names the parameter."""


def check(p: Params, source: str = "parameters") -> None:
    """Raise :class:`ParameterError` naming every value outside its physical bounds or not finite."""
    problems = []
    for name, _, spec, value in _flat_entries(p):
        if not math.isfinite(value):
            problems.append(f"{name} = {value} is not a finite number")
        elif not spec.lo <= value <= spec.hi:
            problems.append(f"{name} = {value:g} {unit_of(name)} is outside the physical range "
                            f"[{spec.lo:g}, {spec.hi:g}] {unit_of(name)}")
    if problems:
        raise ParameterError(f"{source}: " + "; ".join(problems))


# ---------------------------------------------------------------------------
# Defaults: the paper's device and mean participant.  Derivations in
# models/README.md ("Parameters").

def default_params(height_m: float = REFERENCE_HEIGHT_M, weight_kg: float = REFERENCE_WEIGHT_KG,
                   sex: str = "male", l0_m: float = L0_MM * 1e-3) -> Params:
    seg = arm_segments(height_m, weight_kg, sex)
    a = lambda *x: jnp.asarray(x, dtype=float) if len(x) > 1 else jnp.asarray(x[0], dtype=float)
    # Table 3 gear ratios and estimated motor+wave-generator inertias (models/README.md).
    gear = np.array([80.0, 120.0, 120.0, 50.0, 120.0])
    rotor = np.array([1.0e-4, 1.0e-4, 0.4e-4, 0.4e-4, 0.4e-4])
    # Calibrated to the paper's Experiment I (datasets/calibration/README.md): P3, P1, P2, P4 springs,
    # P3 friction; P1/P2 stiffer than P3 as §3.2 requires.
    sliders = SliderParams(
        stiffness_n_per_m=a(2000.0, 1230.0, 132.0, 142.0),
        preload_n=a(0.0, 0.0, 0.74, 0.0),
        coulomb_n=a(4.0, 4.0, 7.66, 2.0),
        stribeck_n=a(1.5, 1.5, 1.5, 1.0),
        viscous_n_s_per_m=a(30.0, 30.0, 15.0, 15.0))
    drives = DriveParams(
        coulomb_nm=a(1.2, 1.8, 0.8, 0.6, 0.4),
        stribeck_nm=a(0.4, 0.6, 0.3, 0.2, 0.15),
        viscous_nm_s_per_rad=a(2.0, 3.0, 1.0, 0.8, 0.5),
        armature_kg_m2=jnp.asarray(rotor * gear**2),
        balance_r2_nm=a(6.0))
    # Maxwell-slip weights: a decreasing-then-flat shape (N/m per element) times the calibrated 0.35.
    w = 0.35 * np.array([120.0, 150.0, 180.0, 200.0, 150.0, 100.0])
    tissue = TissueParams(
        hysteresis_n_per_m=jnp.asarray(np.stack([w, 0.8 * w])),
        elastic_n_per_m=a(91.0, 300.0),                    # upper arm: calibrated
        viscous_n_s_per_m=a(10.0, 10.0),
        radial_stiffness_n_per_m=a(3560.0, 3280.0),        # calibrated inside 2.1-4.5 N/mm (DESIGN §4)
        radial_damping_n_s_per_m=a(20.0, 15.0),
        torsion_nm_per_rad=a(1.72, 1.2),                   # 0.03 N*m/deg
        tilt_nm_per_rad=a(1.53, 3.0),                      # upper arm: calibrated
        rotational_damping_nm_s_per_rad=a(0.05, 0.03))
    shoulder = ShoulderParams(l0_m=a(l0_m), girdle_stiffness_n_per_m=a(5.12e4), girdle_damping_n_s_per_m=a(200.0))
    arm = ArmParams(
        upper_arm_length_m=a(seg["upper_arm"].length_m), forearm_length_m=a(seg["forearm"].length_m),
        hand_length_m=a(seg["hand"].length_m), upper_arm_mass_kg=a(seg["upper_arm"].mass_kg),
        forearm_mass_kg=a(seg["forearm"].mass_kg), hand_mass_kg=a(seg["hand"].mass_kg))
    geometry = GeometryParams(d0_m=a(D0_MM * 1e-3), upper_arm_strap_m=a(L2_MM * 1e-3),
                              forearm_strap_m=a(0.6 * seg["forearm"].length_m))
    return Params(DeviceParams(sliders, drives), ParticipantParams(tissue, shoulder, arm, geometry))


# Parameters the fit identifies by default (flat-name prefixes).  Arm and
# geometry are measured, armature comes from datasheets.
IDENTIFIED_PREFIXES = ("sliders.", "drives.R", "tissue.", "shoulder.")
_NOT_IDENTIFIED_FIELDS = ("armature_kg_m2",)


def identified_names(p: Params | None = None) -> list[str]:
    return [n for n in flat_names(p) if n.startswith(IDENTIFIED_PREFIXES)
            and not n.endswith(_NOT_IDENTIFIED_FIELDS)]
