"""What a fit is asked to do: the recipe (``fit/*.toml``, :class:`FitConfig`) and the names it fits.

The recipe's ``[fit]`` table is read by :func:`coexos_id.fileio.read_toml` and checked by
:func:`coexos_id.fileio.check_table` against :class:`FitConfig`'s fields: their annotations give
the types, their ``metadata`` the allowed choices and bounds.  Checks that need the model or the
data (unknown parameter names, drive friction, considered parameters) are made where the problem
is built (``identify/problem.py``).
"""

from __future__ import annotations

import dataclasses
import fnmatch
from pathlib import Path

from coexos_id import fileio
from coexos_id.model import params
from coexos_id.physics.backend import BACKENDS

DEVICE_PREFIXES = ("sliders.", "drives.")
PARTICIPANT_PREFIXES = ("tissue.", "shoulder.")
# The participant's measured set-up: a lab measures these (tape, scale, the column's scale), so the
# manifest holds them with measurement errors.  A recipe holds them fixed (and may consider them), or
# fits them with their measurement error as the prior ([fit.measured]).
SETUP_PREFIXES = ("geometry.", "arm.")
# The drives' parameters that act between motor and output torque sensor: with the fit's drives
# following the measured angles (``drive_feedforward``) they change the simulated channels by little (the
# generator's values for the defaults: the noise-free model error 245 -> 234 over the bundled cohort,
# nearly all T2; benchmarks/cohort_fit/README.md, session 18), so they
# are not in the default recipe and fitting them draws a warning; identifying them needs motor
# currents (fit/README.md, "Time step").
DRIVE_PARAMETERS_BEHIND_SENSOR = ("coulomb_nm", "stribeck_nm", "viscous_nm_s_per_rad", "armature_kg_m2")
# ... of which the gear friction is left out of the fit's simulation altogether: the feed-forward
# would take it at the measured velocity and the simulated drive at the simulated one, and where a
# joint reverses or starts the two signs differ for a sample -- a 2 N*m spike in T2 that was
# nearly all of the model error at the truth (fit/README.md, "Drive friction").  Refused as unknowns.
DRIVE_FRICTION_LEFT_OUT = ("coulomb_nm", "stribeck_nm")

# Largest simulation step at which the default friction laws are resolved: at 1 ms (and 0.5 ms) the
# forward-mode tangent of d3 matches central differences to 1e-9, at 2 ms it is 1e5 times too large
# and d3 is 1.4 mm off in Experiment I (fit/README.md, "Time step").
COARSEST_RESOLVED_STEP_S = 1e-3

# First-order optimisers of optax that a recipe may name (``optimizer = "adam"``): each is called as
# ``optax.NAME(learning_rate)`` and steps on the gradient ``J^T r`` of the recipe's Jacobian.
OPTAX_OPTIMIZERS = ("adam", "adamw", "nadam", "adabelief", "rmsprop", "sgd")
OPTIMIZERS = ("levenberg-marquardt",) + OPTAX_OPTIMIZERS
# How the Jacobian is computed (``identify/jacobians.py``, ``resolve_jacobian_mode``).
JACOBIAN_MODES = ("auto", "vmap", "loop", "fd")
INTERVALS = ("hac", "gauss-newton")
# The sensors' white noise by their datasheets (experiments/sensors.py): where a recipe file does not
# state a noise level, the fit starts from this one and estimates it from the residuals.
DATASHEET_NOISE = {"displacement_noise_m": 1e-4, "torque_noise_nm": 0.05}


class FitError(ValueError):
    """A fit that cannot be set up or run; the message says what to change."""


def _consider_table(raw) -> tuple[tuple[str, float], ...]:
    """``[fit.consider]`` / ``[fit.measured]``: parameter name = standard deviation -> ((name, sd), ...)
    sorted by name."""
    if not isinstance(raw, dict) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0
                                            for x in raw.values()):
        raise ValueError("must be a table of parameter name = standard deviation (SI, > 0), "
                         "e.g. \"geometry.d0_m\" = 0.002")
    return tuple(sorted((str(n), float(x)) for n, x in raw.items()))


def _field(default, **meta):
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """A fit recipe (``fit/*.toml``, table ``[fit]``); ``metadata`` holds each key's choices and bounds."""
    # Not the drives' friction, viscosity or armature: DRIVE_PARAMETERS_BEHIND_SENSOR.
    device: tuple[str, ...] = ("sliders.*", "drives.R2.balance_r2_nm")
    participant: tuple[str, ...] = ("tissue.*", "shoulder.l0_m", "shoulder.girdle_stiffness_n_per_m")
    fit_offsets: bool = True
    max_iterations: int = _field(15, min=0)
    tolerance: float = _field(1e-6, min=0.0)     # stop when the relative cost decrease is below this
    lambda0: float = _field(1e-2, gt=0.0)
    timestep_s: float = _field(0.0005, gt=0.0)   # simulation step of the fit (data may be logged at any rate);
                                                 # at 1 ms the sliders' stick-slip makes the cost rough and the
                                                 # intervals miss (fit/README.md, "Sensor errors": 73 % -> 90 %)
    substeps: int = _field(20, min=1)            # steps per simulated sample (0.0005 s x 20 = 100 Hz)
    x64: bool = True
    seed: int = 0
    displacement_noise_m: float = _field(5e-4, gt=0.0)   # sigma of d1-d3 (draw-wire noise and resolution)
    torque_noise_nm: float = _field(0.3, gt=0.0)         # sigma of T1-T5
    estimate_displacement_noise: bool = False
    estimate_torque_noise: bool = False
    # re-estimate that noise level from the residuals at the optimum (up or down) and refit; a recipe file
    # that does not state a noise level gets this, starting from the sensors' datasheet level (FitConfig.load)
    torque_offsets: bool = True          # an offset per torque sensor and trial, profiled out (residuals.sensor_errors)
    draw_wire_gain_sd: float = _field(0.0, min=0.0)
    # prior sd of each draw-wire sensor's gain per trial around 1 (the datasheet's linearity class), profiled out;
    # 0: gains taken as 1
    prior_relative_std: float = _field(0.0, min=0.0)     # > 0: weak prior around the start values (MAP)
    backend: str = _field("auto", choices=BACKENDS)
    # the simulation engine: "native" (the C plugin under C MuJoCo, every rollout a lane of mujoco.rollout on
    # all cores: central-difference Jacobians), "mjx" (JAX: GPUs, exact JVPs), "auto" (native on a CPU)
    jacobian: str = _field("auto", choices=JACOBIAN_MODES)
    # "vmap" (exact, all JVP columns at once), "loop" (exact, one compiled JVP per column), "fd" (central
    # differences of step fd_step, all columns and trials in one batched call: no JVP), "auto" (fd on a
    # CPU, vmap on a GPU)
    max_trial_s: float = _field(60.0, gt=0.0)
    drive_feedforward: bool = True       # drives follow the measured angles (tracking-error feed-forward)
    drive_reference: str = _field("measured", choices=("measured", "logged"))
    # "measured": the drives' reference is the measured angles (with drive_feedforward, their tracking error
    # rebuilt from the measured torque); "logged": the reference the device logged (ref_R*_rad) with the
    # drives' PD loop and gear friction, as the device ran them (fit/README.md, "The logged reference")
    feedforward_torque_delay: bool = True
    # the feed-forward reads the measured torque advanced by the trial's fitted torque delay (first order:
    # residuals.drive_feedforward_basis); false: as measured, lagging (fit/README.md, "Feed-forward torque")
    feedforward_torque_lowpass_hz: float = _field(20.0, min=0.0)
    # cutoff of the zero-phase low-pass of the torque the feed-forward reads: its noise is no torque a drive
    # applied (0: none)
    consider: tuple[tuple[str, float], ...] = _field((), parse=_consider_table)
    # ((flat name, sd [SI]), ...): parameters held fixed whose uncertainty the intervals carry (consider
    # covariance; TOML table [fit.consider]; fit/README.md, "Considered parameters")
    consider_iterations: int = _field(8, min=1)   # Levenberg-Marquardt iterations of each considered refit
    measured: tuple[tuple[str, float], ...] = _field((), parse=_consider_table)
    # ((flat name, sd [SI]), ...) of the participant's measured set-up (geometry.*, arm.*) fitted per
    # participant with a Gaussian prior at the manifest's value and the measurement's sd (TOML table
    # [fit.measured]; errors in the set-up, fit/README.md, "Measured set-up")
    profile: tuple[str, ...] = ()
    # globs of fitted parameters whose 95 % intervals are profile likelihoods (identify/profile.py): over the
    # labels ("P03/arm.forearm_length_m") or the flat names ("arm.*": every participant's); each point refits
    # the parameter's block (a participant's, with the device held; the whole problem for a device parameter)
    profile_iterations: int = _field(8, min=1)    # Levenberg-Marquardt iterations of each profile point's refit
    start_transient_s: float = _field(0.02, min=0.0)
    # samples of each trial's first seconds carry no weight: the simulation starts at rest with the drive
    # loop unloaded, a log need not (fit/README.md, "Drive friction")
    end_stop_window_s: float = _field(0.0, min=0.0)
    # > 0: the samples within this time of each arrival of a slider at its end stop that the measured draw
    # wires show carry no weight in any channel: the impact lasts less than a sample interval, so which phase
    # of it a sample reads jumps with the parameters (fit/README.md, "The cost's steps"); 0: every sample counts
    max_step: float = _field(0.5, min=0.0)       # largest LM step per unknown, unconstrained units (0: none)
    pattern_moves: int = _field(0, min=0)
    # k > 0: after every k accepted LM steps, a pattern move along their sum while the cost falls (residuals
    # only; optimize.pattern_move); 0: none
    fd_step: float = _field(1e-2, min=0.0)       # central-difference step where the exact Jacobian explodes (0: never)
    jacobian_blowup: float = _field(1e3, gt=0.0)  # ... i.e. a column grows past this factor of its start value
    intervals: str = _field("hac", choices=INTERVALS)  # "hac": Newey-West sandwich; "gauss-newton": s^2 (J^T J)^-1
    reweight_channels: bool = False      # two-stage: refit with the noise levels the residuals show (fit/README.md)
    optimizer: str = _field("levenberg-marquardt", choices=OPTIMIZERS)  # or a first-order optax optimiser on J^T r
    learning_rate: float = _field(0.02, gt=0.0)  # optax optimisers: step size (unconstrained units for adam & co.)
    shooting_segments: int = _field(1, min=1)
    # > 1: first a multiple-shooting stage with this many segments per trial (identify/shooting.py), then
    # single shooting from its result; 1: single shooting only
    shooting_iterations: int = _field(8, min=1)  # iterations of that stage at most

    @property
    def feedforward(self) -> bool:
        """Whether the drives' reference carries the tracking-error feed-forward rebuilt from the measured
        torque (``drive_feedforward`` on the measured angles; a logged reference needs none)."""
        return self.drive_feedforward and self.drive_reference == "measured"

    @classmethod
    def load(cls, path: Path | str) -> FitConfig:
        """The recipe's ``[fit]`` table; every problem is one line naming the file and the key."""
        doc = fileio.read_toml(path, "fit config", FitError)
        outside = sorted(set(doc) - {"fit"})
        if outside:            # a misspelled table would otherwise leave the recipe at its defaults unnoticed
            raise FitError(f"{path}: {outside} outside the [fit] table; a recipe holds [fit], [fit.consider] and "
                           "[fit.measured] only (fit/README.md)")
        if "fit" not in doc:     # an empty or cut file would otherwise run the built-in defaults unnoticed
            raise FitError(f"{path}: no [fit] table; a recipe holds its settings in [fit] (fit/README.md; "
                           "fit/default.toml is an example)")
        kw, problems = fileio.check_table(doc.get("fit", {}), cls, "fit")
        if problems:
            raise FitError("\n".join(f"{path}: {p}" for p in problems))
        for key, group in (("displacement_noise_m", "displacement"), ("torque_noise_nm", "torque")):
            if key not in kw:                 # not stated: estimated from the data, from the datasheet's level
                kw.setdefault(f"estimate_{group}_noise", True)
                kw[key] = DATASHEET_NOISE[key]
        return cls(**kw)


def select_names(patterns: tuple[str, ...], allowed_prefixes: tuple[str, ...], what: str) -> tuple[str, ...]:
    """Expand glob patterns over the identifiable names; a pattern that matches nothing is an error."""
    pool = [n for n in params.flat_names() if n.startswith(allowed_prefixes) and not n.endswith("armature_kg_m2")]
    out = []
    for pat in patterns:
        hits = [n for n in pool if fnmatch.fnmatchcase(n, pat)]
        if not hits:
            raise FitError(f"{what} pattern {pat!r} matches no parameter; {what} parameters start with "
                           f"{allowed_prefixes} (see `coexos-id params --list`)")
        out += [h for h in hits if h not in out]
    return tuple(out)
