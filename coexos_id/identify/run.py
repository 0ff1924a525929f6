"""The fitting driver: data -> problem -> Levenberg-Marquardt loop -> parameter file, MJCF and report.

The maths is in ``fit.py``; this module owns the loop, the progress bar,
logging, checkpoints (resume) and the output files.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import logging
import math
import sys
import time
import tomllib
from pathlib import Path

import jax
import numpy as np
from scipy.signal import savgol_filter

from coexos_id.identify import residuals as F
from coexos_id.identify import shooting
from coexos_id.model import params as P
from coexos_id.physics.forces import Condition, SimConfig, default_sim_config
from coexos_id.physics.sim import Simulator

log = logging.getLogger("coexos_id.identify.residuals")

DEVICE_PREFIXES = ("sliders.", "drives.")
# The drives' parameters that act between motor and output torque sensor: with the fit's drives
# following the measured angles (``drive_feedforward``) they change no simulated channel, so they
# are not in the default recipe and fitting them draws a warning; identifying them needs motor
# currents (fit/README.md, "Time step").
DRIVE_PARAMETERS_BEHIND_SENSOR = ("coulomb_nm", "stribeck_nm", "viscous_nm_s_per_rad", "armature_kg_m2")
# ... of which the gear friction is left out of the fit's simulation altogether: the feed-forward
# would take it at the measured velocity and the simulated drive at the simulated one, and where a
# joint reverses or starts the two signs differ for a sample -- a 2 N*m spike in T2 that was
# nearly all of the model error at the truth (fit/README.md, "Drive friction").  Refused as unknowns.
DRIVE_FRICTION_LEFT_OUT = ("coulomb_nm", "stribeck_nm")
PARTICIPANT_PREFIXES = ("tissue.", "shoulder.")


# Largest simulation step at which the default friction laws are resolved: at 1 ms (and 0.5 ms) the
# forward-mode tangent of d3 matches central differences to 1e-9, at 2 ms it is 1e5 times too large
# and d3 is 1.4 mm off in Experiment I (fit/README.md, "Time step").
COARSEST_RESOLVED_STEP_S = 1e-3


# First-order optimisers of optax that a recipe may name (``optimizer = "adam"``): each is called as
# ``optax.NAME(learning_rate)`` and steps on the gradient ``J^T r`` of the recipe's Jacobian.
OPTAX_OPTIMIZERS = ("adam", "adamw", "nadam", "adabelief", "rmsprop", "sgd")
OPTIMIZERS = ("levenberg-marquardt",) + OPTAX_OPTIMIZERS
OPTAX_PATIENCE = 50         # iterations without a gain of `tolerance` after which an optax fit stops


class FitError(ValueError):
    """A fit that cannot be set up or run; the message says what to change."""


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """A fit recipe (``fit/*.toml``)."""
    # Not the drives' friction, viscosity or armature: DRIVE_PARAMETERS_BEHIND_SENSOR.
    device: tuple[str, ...] = ("sliders.*", "drives.R2.balance_r2_nm")
    participant: tuple[str, ...] = ("tissue.*", "shoulder.l0_m", "shoulder.girdle_stiffness_n_per_m")
    fit_offsets: bool = True
    max_iterations: int = 15
    tolerance: float = 1e-6              # stop when the relative cost decrease is below this
    lambda0: float = 1e-2
    timestep_s: float = 0.001            # simulation step of the fit (data may be logged at any rate);
                                         # > 1 ms under-resolves the sliders' stick-slip (fit/README.md)
    substeps: int = 10                   # steps per simulated sample (0.001 s x 10 = 100 Hz)
    x64: bool = True
    seed: int = 0
    displacement_noise_m: float = 5e-4   # sigma of d1-d3 (draw-wire noise and resolution)
    torque_noise_nm: float = 0.3         # sigma of T1-T5
    prior_relative_std: float = 0.0      # > 0: weak prior around the start values (MAP), relative width
    jacobian: str = "auto"               # "vmap" (exact, all JVP columns at once), "loop" (exact, one compiled
                                         # JVP per column), "fd" (central differences of step fd_step, all
                                         # columns and trials in one batched call: no JVP), "auto" (fd on a
                                         # CPU, vmap on a GPU)
    max_trial_s: float = 60.0
    drive_feedforward: bool = True       # drives follow the measured angles (tracking-error feed-forward)
    consider: tuple[tuple[str, float], ...] = ()  # ((flat name, sd [SI]), ...): parameters held fixed
                                         # whose uncertainty the intervals carry (consider covariance; TOML
                                         # table [fit.consider]; fit/README.md, "Considered parameters")
    consider_iterations: int = 8         # Levenberg-Marquardt iterations of each considered parameter's refit
    start_transient_s: float = 0.02      # samples of each trial's first seconds carry no weight: the
                                         # simulation starts at rest with the drive loop unloaded, a log
                                         # need not (fit/README.md, "Drive friction")
    max_step: float = 0.5                # largest LM step per unknown, unconstrained units (0: none)
    fd_step: float = 1e-2                # central-difference step where the exact Jacobian explodes (0: never)
    jacobian_blowup: float = 1e3         # ... i.e. a column grows past this factor of its start value
    intervals: str = "hac"               # "hac": Newey-West sandwich; "gauss-newton": s^2 (J^T J)^-1
    reweight_channels: bool = False      # two-stage: refit with the noise levels the residuals show (fit/README.md)
    optimizer: str = "levenberg-marquardt"   # or a first-order optax optimiser (OPTAX_OPTIMIZERS) on J^T r
    learning_rate: float = 0.02          # optax optimisers: step size (unconstrained units for adam & co.)
    shooting_segments: int = 1           # > 1: first a multiple-shooting stage with this many segments per
                                         # trial (coexos_id/identify/shooting.py), then single shooting from its result
    shooting_iterations: int = 8         # iterations of that stage at most

    @classmethod
    def load(cls, path: Path | str) -> "FitConfig":
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise FitError(f"{path}: no such fit config") from None
        except tomllib.TOMLDecodeError as e:
            raise FitError(f"{path}: not valid TOML ({e})") from None
        table = doc.get("fit", {})
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(table) - set(known))
        if unknown:
            raise FitError(f"{path}: unknown key(s) {unknown} in [fit]; known: {sorted(known)}")
        kw = {}
        for k, v in table.items():
            want = known[k].type
            if k == "consider":
                if not isinstance(v, dict) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                      and x > 0 for x in v.values()):
                    raise FitError(f"{path}: [fit.consider] must be a table of parameter name = standard "
                                   "deviation (SI, > 0), e.g. \"geometry.d0_m\" = 0.002")
                v = tuple(sorted((str(n), float(x)) for n, x in v.items()))
            elif k in ("device", "participant"):
                if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
                    raise FitError(f"{path}: [fit] {k} must be a list of parameter-name patterns")
                v = tuple(v)
            elif "int" in str(want) and not isinstance(v, int):
                raise FitError(f"{path}: [fit] {k} must be an integer, got {v!r}")
            elif "float" in str(want) and not isinstance(v, (int, float)):
                raise FitError(f"{path}: [fit] {k} must be a number, got {v!r}")
            elif k == "intervals" and v not in ("hac", "gauss-newton"):
                raise FitError(f"{path}: [fit] intervals must be 'hac' or 'gauss-newton', got {v!r}")
            elif k == "optimizer" and v not in OPTIMIZERS:
                raise FitError(f"{path}: [fit] optimizer must be one of {list(OPTIMIZERS)}, got {v!r}")
            elif k in ("shooting_segments", "shooting_iterations") and isinstance(v, int) and v < 1:
                raise FitError(f"{path}: [fit] {k} must be at least 1 (shooting_segments = 1: single shooting)")
            elif k == "consider_iterations" and isinstance(v, int) and not isinstance(v, bool) and v < 1:
                raise FitError(f"{path}: [fit] consider_iterations must be at least 1, got {v}")
            elif k == "jacobian" and v not in F.JACOBIAN_MODES:
                raise FitError(f"{path}: [fit] jacobian must be one of {list(F.JACOBIAN_MODES)}, got {v!r}")
            elif "bool" in str(want) and not isinstance(v, bool):
                raise FitError(f"{path}: [fit] {k} must be true or false, got {v!r}")
            kw[k] = v
        return cls(**kw)


def select_names(patterns: tuple[str, ...], allowed_prefixes: tuple[str, ...], what: str) -> tuple[str, ...]:
    """Expand glob patterns over the identifiable names; a pattern that matches nothing is an error."""
    pool = [n for n in P.flat_names() if n.startswith(allowed_prefixes) and not n.endswith("armature_kg_m2")]
    out = []
    for pat in patterns:
        hits = [n for n in pool if fnmatch.fnmatchcase(n, pat)]
        if not hits:
            raise FitError(f"{what} pattern {pat!r} matches no parameter; {what} parameters start with "
                           f"{allowed_prefixes} (see `coexos-id params --list`)")
        out += [h for h in hits if h not in out]
    return tuple(out)


def load_prior(path: Path | str) -> tuple[P.Params, dict[str, float]]:
    """A ``--prior`` file (a cohort fit's params.json) -> (its parameters, {flat name: cohort std}).

    The parameters are the start and the fixed device values of a new-patient fit; the cohort's
    spread of each participant parameter (``cohort.NAME.std``), where there is one, is the width
    of its Gaussian prior.
    """
    path = Path(path)
    p = P.load(path)
    cohort = json.loads(path.read_text()).get("cohort", {})
    if not isinstance(cohort, dict) or not all(isinstance(c, dict) for c in cohort.values()):
        raise FitError(f"{path}: 'cohort' must map parameter names to {{'mean', 'std', 'unit'}} (as "
                       "`coexos-id fit` writes it); remove it to use the parameters without a prior")
    std = {}
    for n, c in cohort.items():
        v = c.get("std")
        if v is None:
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise FitError(f"{path}: cohort.{n}.std must be a non-negative number, got {v!r}")
        if v > 0:
            std[n] = float(v)
    return p, std


# ---------------------------------------------------------------------------
# Data

@dataclasses.dataclass(frozen=True)
class RawTrial:
    """A trial as loaded from a dataset: columns (SI) and what the manifest says about it."""
    trial_id: str
    participant: str
    columns: dict
    lock: np.ndarray       # (6,)
    strapped: np.ndarray   # (2,)
    experiment: str = ""
    base: P.Params | None = None            # the participant's fixed parameters (None: the fit's base)
    delays_s: tuple[float, float] = (0.0, 0.0)   # importer's estimates (draw-wire, torque): start values


def raw_trials_from_dataset(ds) -> list[RawTrial]:
    """Trials of a ``datasets.Dataset`` in the fit's form, with each participant's measured set-up."""
    from coexos_id.data import trialio
    out = []
    bases = {p.id: p.base_params() for p in ds.manifest.participants}
    for tr in ds.trials():
        cols = {trialio.TIME: np.asarray(tr.time_s)}
        for i, c in enumerate(trialio.ANGLES):
            cols[c] = np.asarray(tr.angles_rad[:, i])
        for i, c in enumerate(trialio.TORQUES):
            cols[c] = np.asarray(tr.torques_nm[:, i])
        for i, c in enumerate(trialio.DISPLACEMENTS):
            cols[c] = np.asarray(tr.d_m[:, i])
        cond = tr.info.condition()
        delays = (tr.info.delay_of("d3_m"), tr.info.delay_of("torque_R2_nm"))
        out.append(RawTrial(tr.info.id, tr.info.participant, cols, np.asarray(cond.lock), np.asarray(cond.strapped),
                            tr.info.experiment, bases[tr.info.participant], delays))
    return out


def prepare(raw: RawTrial, sim: Simulator, max_trial_s: float, base: P.Params,
            feedforward: SimConfig | None = None, start_transient_s: float = 0.0) -> tuple[F.TrialData, int]:
    """Measured channels -> reference for the drives and weighted targets (NumPy, unpadded).

    ``feedforward``: the fit's simulation settings; with it the drives' reference
    carries the tracking-error feed-forward of ``fit.drive_feedforward_basis`` so
    that the simulated joints follow the measured angles instead of lagging them.
    Samples before ``start_transient_s`` get zero weight.
    """
    c = raw.columns
    t = np.asarray(c["time_s"], float)
    t = t - t[0]
    if t[-1] > max_trial_s:
        raise FitError(f"trial {raw.trial_id}: {t[-1]:.1f} s is longer than max_trial_s = {max_trial_s} s; "
                       "cut it or raise the limit in the fit config")
    angles = np.stack([c[f"angle_R{i}_rad"] for i in range(1, 6)], axis=1)
    n_sim = int(np.floor(t[-1] / sim.dt)) + 1
    n_sim -= n_sim % sim.substeps
    t_sim = np.arange(n_sim) * sim.dt
    q = np.stack([np.interp(t_sim, t, angles[:, j]) for j in range(5)], axis=1)
    # The encoders are quantised: smooth before differentiating (window ~50 ms, cubic).
    win = max(5, int(round(0.05 / sim.dt)) | 1)
    q_raw = q
    q = savgol_filter(q_raw, win, 3, axis=0, mode="interp")
    qd = np.gradient(q, sim.dt, axis=0)
    d = np.stack([c[k] for k in F.CHANNELS_D], axis=1)
    tq = np.stack([c[k] for k in F.CHANNELS_T], axis=1)
    fixed = base if raw.base is None else P.Params(base.device, raw.base.participant)
    ff_e = ff_ed = None
    if feedforward is not None:
        fixed = without_drive_friction(fixed)
        qdd = savgol_filter(q_raw, win, 3, deriv=2, delta=sim.dt, axis=0, mode="interp")
        tq_sim = np.stack([np.interp(t_sim, t, tq[:, j]) for j in range(5)], axis=1)
        ff_e, ff_ed = F.drive_feedforward_basis(q, qd, qdd, tq_sim, np.asarray(fixed.device.drives.armature_kg_m2),
                                                feedforward, sim.dt)
    weight = (t >= start_transient_s).astype(float)[:, None]
    return F.TrialData(Condition(np.asarray(raw.lock, float), np.asarray(raw.strapped, float)), q, qd, t,
                       d, tq, np.ones_like(d) * weight, np.ones_like(tq) * weight, jax.tree.map(np.asarray, fixed),
                       ff_e, ff_ed), n_sim


def without_drive_friction(p: P.Params) -> P.Params:
    """``p`` with the drives' gear friction (``DRIVE_FRICTION_LEFT_OUT``) at zero: the fit's simulated drives.

    The torque sensors read the drive torque after the gear friction, so the links move with what the
    sensors measure whatever the friction is; the feed-forward reconstructs the PD torque from that
    measurement.  Taking the friction out of both, rather than computing it once at the measured and
    once at the simulated velocity, leaves nothing for the two to disagree on.
    """
    dr = p.device.drives
    zeros = np.zeros_like(np.asarray(dr.coulomb_nm, float))
    drives = dataclasses.replace(dr, coulomb_nm=zeros, stribeck_nm=zeros)
    return dataclasses.replace(p, device=dataclasses.replace(p.device, drives=drives))


def consider_shifts(pb: Problem, u: np.ndarray, cfg: FitConfig, converged: bool = True, r0=None, J0=None,
                    ) -> tuple[np.ndarray, list[str], list[float]]:
    """How far the estimate moves when a parameter held fixed is one standard deviation off (consider analysis).

    For each entry of ``cfg.consider`` and each sign: the fixed value moved by one standard
    deviation, a Levenberg-Marquardt refit from ``u`` (at most ``cfg.consider_iterations``), the
    move of the unknowns.  Refits of both signs, not the first-order shift ``-(J^T J)^-1 J^T C``
    (``fit.consider_covariance``): on the recovery problem a 0.5 mm error of d0 moved l0 by 30-38
    standard errors one way and 9 the other, against 12 from first order (fit/README.md,
    "Considered parameters").  The fixed values are data of the batch, so nothing recompiles.  A
    device parameter is one entry shared by every trial; a participant's (set-up, anthropometrics)
    one per participant, their measurement errors being independent; entries that change no
    residual are skipped.  Returns ``(shifts (n_unknowns, 2 m), labels, sds)``, the columns of the
    +1 sd refits first, then of the -1 sd ones; the covariance they add is ``shifts @ shifts.T / 2``.
    ``converged = False`` (``u`` is not the optimum): the moves are taken against a refit of the
    unshifted problem, so that what the refits still converge does not count as a shift.
    ``r0``, ``J0``: the objective and its Jacobian at ``u`` where the caller has them.
    """
    owners = [t.participant for t in pb.trials]
    if r0 is None or J0 is None:
        r0, J0, _ = pb.evaluate(u, "recipe")
    cost0 = 0.5 * float(r0 @ r0)
    log.info("consider analysis: %s moved by +-1 sd, a refit of at most %d iterations each%s",
             ", ".join(n for n, _ in cfg.consider), cfg.consider_iterations,
             "" if converged else " (and one of the unshifted problem: the fit had not converged)")
    ref = u if converged else _refit(pb, u, r0, J0, cfg)
    plus, minus, labels, sds = [], [], [], []
    for name, sd in cfg.consider:
        groups = ([(name, [True] * len(owners))] if name.startswith(DEVICE_PREFIXES) else
                  [(f"{pid}/{name}", [o == pid for o in owners]) for pid in pb.participants])
        for label, mask in groups:
            moved = []
            for sign in (1.0, -1.0):
                shifted = with_fixed_shift(pb, name, sign * sd, mask)
                r = shifted.evaluate(u)[0]
                if 0.5 * float(r @ r) == cost0:
                    break                                 # the parameter does not reach these trials
                moved.append(_refit(shifted, u, r, J0, cfg) - ref)
            if len(moved) == 2:
                plus.append(moved[0])
                minus.append(moved[1])
                labels.append(label)
                sds.append(sd)
    if not labels:
        return np.zeros((u.size, 0)), [], []
    return np.stack(plus + minus, axis=1), labels, sds


def _refit(pb: Problem, u: np.ndarray, r: np.ndarray, J: np.ndarray, cfg: FitConfig) -> np.ndarray:
    """A Levenberg-Marquardt refit from ``u`` (residual ``r``, Jacobian ``J`` of a nearby problem): the
    fit's own loop (:func:`levenberg_marquardt`), at most ``cfg.consider_iterations`` iterations."""
    return levenberg_marquardt(pb, cfg, u, r, J, None, iterations=cfg.consider_iterations,
                               final_jacobian=False, label="consider refit").u


@dataclasses.dataclass
class LMState:
    """Where :func:`levenberg_marquardt` stopped: the point, its residual (and Jacobian, unless the
    caller did not want the last one), the damping, the costs, iterations run and central-difference
    Jacobians taken."""
    u: np.ndarray
    r: np.ndarray
    J: np.ndarray
    r_t: object
    lam: float
    history: list
    iterations: int
    converged: bool
    n_fd: int


def levenberg_marquardt(pb: Problem, cfg: FitConfig, u: np.ndarray, r: np.ndarray, J: np.ndarray, r_t, *,
                        iterations: int, lam: float | None = None, history: list | None = None,
                        final_jacobian: bool = True, on_step=None, label: str = "") -> LMState:
    """The fit's Levenberg-Marquardt loop on ``pb``'s recipe objective, from ``u`` with ``r``, ``J``.

    Each iteration: steps ``F.lm_step(J, r, lam)`` clipped to ``cfg.max_step``, lambda x4 until the cost
    falls (10 tries), /3 after a step.  With exact Jacobians (``jacobian != "fd"``, ``fd_step > 0``) it
    guards them: where a column grows past ``cfg.jacobian_blowup`` times its start value, or the last
    step's gain ratio was below 1/4 (a rough cost), the step uses central differences; where no step of
    the exact Jacobian helps, it retries once with them.  Stops when no step lowers the cost
    (converged), the relative fall is below ``cfg.tolerance``, or after ``iterations``.
    ``final_jacobian = False``: the Jacobian at the end point is not computed (``J`` is the last one used).
    ``on_step(state)`` after every accepted step (checkpoint, progress bar); ``label`` prefixes the
    log lines (a refit's are not the fit's).
    """
    say = f"{label}: " if label else ""
    lam = cfg.lambda0 if lam is None else lam
    cost = 0.5 * float(r @ r)
    history = [cost] if not history else list(history)
    guard = _guarded(pb, cfg)
    sane = _jacobian_check(J, cfg)
    st = LMState(u, r, J, r_t, lam, history, 0, False, 0)
    use_fd = False
    for it in range(iterations):
        st.iterations = it + 1
        if guard and (use_fd or not sane(st.J)):
            # Forward-mode tangents grow without bound where the stick-slip of a slider turns chaotic
            # (fit/README.md, "Uncertainty"): the exact derivative of that point is useless for a step,
            # and so is a linear model that predicted the last step badly.
            log.info("%siteration %d: %s; using central differences (step %.3g)", say, it + 1,
                     "the linear model predicted the last step badly" if use_fd and sane(st.J)
                     else "the exact Jacobian explodes (stick-slip)", cfg.fd_step)
            st.J = _fd_jacobian(pb, st.u)
            st.n_fd += 1
        accepted = False
        for attempt in range(2):
            for _ in range(10):                       # inner loop: raise lambda until the step helps
                du = F.lm_step(st.J, st.r, st.lam)
                if cfg.max_step > 0 and np.max(np.abs(du)) > cfg.max_step:
                    du = du * (cfg.max_step / np.max(np.abs(du)))     # trust region in unconstrained units
                r_new = pb.evaluate(st.u + du)[0]
                cost_new = 0.5 * float(r_new @ r_new) if np.all(np.isfinite(r_new)) else math.inf
                if cost_new < cost:
                    accepted = True
                    break
                st.lam *= 4.0
            if accepted or not guard or attempt == 1:
                break
            log.info("%siteration %d: no step of the exact Jacobian helps; retrying with central differences",
                     say, it + 1)
            st.J = _fd_jacobian(pb, st.u)
            st.n_fd += 1
            st.lam = cfg.lambda0
        if not accepted:
            log.info("%sno step lowers the cost any more (lambda %.3g): converged", say, st.lam)
            st.converged = True
            break
        predicted = cost - 0.5 * float(np.sum((st.r + st.J @ du) ** 2))
        use_fd = (cost - cost_new) < 0.25 * predicted          # gain ratio below 1/4: a rough cost
        rel = (cost - cost_new) / max(cost, 1e-300)
        st.u, st.r, cost = st.u + du, r_new, cost_new
        st.lam = max(st.lam / 3.0, 1e-9)
        st.history.append(cost)
        st.converged = bool(rel < cfg.tolerance or np.max(np.abs(du)) < 1e-8)
        if final_jacobian or not (st.converged or it + 1 == iterations):
            st.r, st.J, st.r_t = pb.evaluate(st.u, "recipe")
        if on_step is not None:
            on_step(st)
        if st.converged:
            break
    return st


def _guarded(pb: Problem, cfg: FitConfig) -> bool:
    """Whether exact Jacobians are checked and replaced by central differences where they mislead
    (with ``jacobian = "fd"`` every Jacobian is one already)."""
    return cfg.fd_step > 0 and pb.jacobian_mode != "fd"


def _fd_jacobian(pb: Problem, u: np.ndarray) -> np.ndarray:
    """Central differences at a macroscopic step: the slope of a cost that is rough at small scales."""
    return pb.evaluate(u, "fd")[1]


def _jacobian_check(J0: np.ndarray, cfg: FitConfig):
    """A test of later Jacobians against the column norms of ``J0``: finite and no column grown past
    ``cfg.jacobian_blowup`` times its norm there (the scale of an exploding Jacobian)."""
    ref_norms = np.maximum(np.linalg.norm(J0, axis=0), 1e-300)

    def sane(J) -> bool:
        norms = np.linalg.norm(J, axis=0)
        return bool(np.all(np.isfinite(J)) and np.all(norms < cfg.jacobian_blowup * ref_norms))
    return sane


def with_fixed_shift(pb: Problem, name: str, delta: float, mask=None) -> Problem:
    """``pb`` with the fixed parameter ``name`` moved by ``delta`` (in the trials where ``mask``; default all)."""
    mask = [True] * len(pb.trials) if mask is None else mask
    batch = pb.batch
    bases = [jax.tree.map(lambda a, k=k: np.asarray(a[k]), batch.base) for k in range(len(mask))]
    bases = [P.with_values(b, (name,), np.array([P.to_flat(b)[name] + delta])) if m else b
             for b, m in zip(bases, mask)]
    stacked = jax.tree.map(lambda old, *x: np.stack([np.asarray(v) for v in x]).astype(np.asarray(old).dtype),
                           batch.base, *bases)            # the batch's dtypes: no recompile
    return dataclasses.replace(pb, batch=dataclasses.replace(batch, base=stacked))


def pad_batch(trials: list[F.TrialData], n_sims: list[int], cfg: FitConfig) -> F.TrialData:
    """Pad every trial to the longest one (padding carries zero weight) and stack."""
    n = max(n_sims)
    m = max(tr.t_meas.size for tr in trials)
    out = []
    for tr in trials:
        ps, pm = n - tr.q_ref.shape[0], m - tr.t_meas.size
        q = np.concatenate([tr.q_ref, np.repeat(tr.q_ref[-1:], ps, 0)])
        qd = np.concatenate([tr.qd_ref, np.zeros((ps, 5))])
        pad = lambda a: np.concatenate([a, np.zeros((pm,) + a.shape[1:])])
        t_meas = np.concatenate([tr.t_meas, np.full(pm, tr.t_meas[-1])])
        ff = {}
        if tr.ff_e is not None:     # past the end: no tracking error (the reference holds still)
            ff = {"ff_e": np.concatenate([tr.ff_e, np.zeros((4, ps, 5))], 1),
                  "ff_ed": np.concatenate([tr.ff_ed, np.zeros((4, ps, 5))], 1)}
        out.append(F.TrialData(tr.cond, q, qd, t_meas, pad(tr.d_meas), pad(tr.t2_meas),
                               pad(tr.d_weight) / cfg.displacement_noise_m, pad(tr.t_weight) / cfg.torque_noise_nm,
                               tr.base, **ff))
    return jax.tree.map(lambda *x: np.stack(x), *out)


# ---------------------------------------------------------------------------
# The fit

@dataclasses.dataclass
class FitResult:
    layout: F.FitLayout
    u: np.ndarray
    x: np.ndarray
    ci95: tuple[np.ndarray, np.ndarray]
    cov_u: np.ndarray
    correlation: np.ndarray
    cost_history: list[float]
    iterations: int
    converged: bool
    residual_rms: dict[str, float]
    identifiability: list[dict]
    singular_values: np.ndarray
    wall_time_s: float
    params_by_participant: dict[str, P.Params]
    residuals_by_trial: np.ndarray
    trials: list[RawTrial]
    uncertainty: dict = dataclasses.field(default_factory=dict)   # how the intervals were made (see fit/README.md)


@dataclasses.dataclass
class Problem:
    """A fit set up: the layout, the padded trials, the compiled functions, the start and the prior.

    ``evaluate`` is the whole objective: the weighted residuals of every trial, the prior's rows,
    and (on request) their Jacobian with respect to the unconstrained unknowns ``u``.
    """
    layout: F.FitLayout
    trials: list[RawTrial]
    batch: F.TrialData
    device_names: tuple[str, ...]
    part_names: tuple[str, ...]
    participants: tuple[str, ...]
    first: dict                   # participant id -> one of their trials (its measured set-up)
    u0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    prior: F.Prior | None
    residuals_fn: object
    jacobians_fn: object
    jacobian_mode: str            # as resolved (fit.resolve_jacobian_mode)
    fd_step: float
    sim: Simulator

    def evaluate(self, u, jacobian: str | None = None):
        """``(r, J, r_by_trial)``; ``jacobian``: None, ``"recipe"`` (the recipe's mode) or ``"fd"``."""
        cols = [self.layout.trial_columns(i) for i in range(len(self.trials))]
        U = np.stack([u[c] for c in cols])
        r_t = np.asarray(self.residuals_fn(U, self.batch))
        J_t = None
        if jacobian == "recipe":
            J_t = np.asarray(self.jacobians_fn(U, self.batch))
        elif jacobian == "fd":
            J_t = F.central_differences(self.residuals_fn, U, self.batch, self.fd_step)
        r, J = F.assemble(self.layout, r_t, J_t)
        if self.prior is not None:
            x = np.asarray(F.to_physical(u, self.lo, self.hi))
            r = np.concatenate([r, self.prior.residual(x)])
            if J is not None:
                J = np.concatenate([J, self.prior.jacobian(np.asarray(F.dphys_du(u, self.lo, self.hi)))])
        return r, J, r_t

    def cost(self, u=None) -> float:
        """Half the sum of squares of the objective (no Jacobian); at the start values by default."""
        r = self.evaluate(self.u0 if u is None else u)[0]
        return 0.5 * float(r @ r)


def build_problem(trials: list[RawTrial], cfg: FitConfig, *, base: P.Params | None = None,
                  prior: P.Params | None = None, prior_std: dict[str, float] | None = None,
                  participant_only: bool = False, sim: Simulator | None = None,
                  u_start: np.ndarray | None = None, reuse: Problem | None = None) -> Problem:
    """Everything :func:`run_fit` iterates on (arguments as there), from the trials and the recipe.

    ``u_start``: start from these unconstrained values instead of the base's (a continued fit).
    ``reuse``: a problem of the same trials and unknowns whose compiled functions and simulator
    serve here too (the weights are data, so a reweighted problem needs no new compile).
    """
    if not trials:
        raise FitError("no trials to fit")
    base = prior if prior is not None else (base or P.default_params())
    device_names = () if participant_only else select_names(cfg.device, DEVICE_PREFIXES, "device")
    part_names = select_names(cfg.participant, PARTICIPANT_PREFIXES, "participant")
    trial_names = F.OFFSET_NAMES if cfg.fit_offsets else ()
    participants = tuple(dict.fromkeys(t.participant for t in trials))
    ids = [t.trial_id for t in trials]
    if len(set(ids)) != len(ids):
        raise FitError(f"trial ids must be unique, got {ids}")
    layout = F.FitLayout(device_names, part_names, participants, trial_names, tuple(ids),
                         tuple(t.participant for t in trials))
    if cfg.x64 != bool(jax.config.jax_enable_x64):
        # The precision is a process setting; `coexos-id fit` sets it from the recipe before anything runs.
        log.warning("the fit recipe asks for %s but JAX runs in %s: call coexos_id.jaxsetup.configure(x64=%s) "
                    "before the first JAX computation (the command line does)",
                    "float64" if cfg.x64 else "float32", "float64" if jax.config.jax_enable_x64 else "float32",
                    cfg.x64)
    sim = reuse.sim if reuse is not None else (sim or Simulator("right", "male", cfg.substeps,
                                                                timestep=cfg.timestep_s))
    if sim.dt > COARSEST_RESOLVED_STEP_S * (1 + 1e-9):
        log.warning("fit time step %.2g ms: above %.0f ms the sliders' stick-slip is not resolved (exact "
                    "Jacobians explode, the cost is rough, d3 is off by ~1 mm; fit/README.md 'Time step')",
                    sim.dt * 1e3, COARSEST_RESOLVED_STEP_S * 1e3)
    hidden = [n for n in device_names if n.startswith("drives.") and n.endswith(DRIVE_PARAMETERS_BEHIND_SENSOR)]
    left_out = [n for n in hidden if n.endswith(DRIVE_FRICTION_LEFT_OUT)]
    if left_out and cfg.drive_feedforward:
        raise FitError(f"{', '.join(left_out)}: with drive_feedforward the fit's drives carry no gear friction "
                       "(it acts behind the output torque sensors, and the feed-forward supplies what the "
                       "measured motion needed), so these cannot be fitted; drop them from the recipe's "
                       "`device` list (identifying drive friction needs motor currents)")
    if hidden and cfg.drive_feedforward:
        log.warning("%s act between motor and output torque sensor: with drive_feedforward the simulated "
                    "channels do not depend on them (not identifiable; their intervals will say so). "
                    "Identifying drive friction needs motor currents.", ", ".join(hidden))
    sim_cfg = default_sim_config()
    fitted = set(device_names) | set(part_names)
    known = P.to_flat(base)
    for name, sd in cfg.consider:
        if name not in known:
            raise FitError(f"consider: unknown parameter {name!r} (`coexos-id params --list` lists the names)")
        if name in fitted:
            raise FitError(f"consider: {name} is fitted; only parameters held fixed can be considered")
        if name.startswith("drives."):
            raise FitError(f"consider: {name}: the drives' parameters enter the feed-forward built before the "
                           "fit and cannot be considered")
        if not sd > 0:
            raise FitError(f"consider: {name}: the standard deviation must be > 0, got {sd}")
    if not 0.0 <= cfg.start_transient_s < 1.0:
        raise FitError(f"start_transient_s = {cfg.start_transient_s}: expected a few samples' worth, "
                       "0 <= start_transient_s < 1 s")
    prepared = [prepare(t, sim, cfg.max_trial_s, base, sim_cfg if cfg.drive_feedforward else None,
                        cfg.start_transient_s) for t in trials]
    batch = pad_batch([p for p, _ in prepared], [n for _, n in prepared], cfg)
    if cfg.jacobian == "fd" and cfg.fd_step <= 0:
        raise FitError("jacobian = 'fd' needs fd_step > 0 (the central-difference step, unconstrained units)")
    mode = F.resolve_jacobian_mode(cfg.jacobian)
    if reuse is not None and reuse.layout == layout and reuse.jacobian_mode == mode:
        residuals_fn, jacobians_fn = reuse.residuals_fn, reuse.jacobians_fn
    else:
        residuals_fn, jacobians_fn = F.make_batch_functions(sim, layout, sim_cfg, mode, cfg.fd_step)

    # Start values: the base (or prior) parameters, each participant's measured set-up, and the
    # importer's delay estimates for the offsets.
    first = {t.participant: t for t in reversed(trials)}
    x0 = []
    for n in device_names:
        x0.append(P.to_flat(base)[n])
    for pid in participants:
        raw = first[pid]
        flat = P.to_flat(base if raw.base is None else P.Params(base.device, raw.base.participant))
        if prior is not None:
            flat.update({k: v for k, v in P.to_flat(prior).items() if k.startswith(PARTICIPANT_PREFIXES)})
        for n in part_names:
            x0.append(flat[n])
    for t in trials:
        for n in trial_names:
            x0.append(t.delays_s[F.OFFSET_NAMES.index(n)])
    x0 = np.array(x0)
    names_global = ([*device_names] + [n for _ in participants for n in part_names]
                    + [n for _ in trials for n in trial_names])
    lo, hi = F.bounds(names_global)
    pri = None
    mean, std = np.full(x0.size, np.nan), np.full(x0.size, np.nan)
    if prior_std:
        for j, n in enumerate(names_global):
            if prior_std.get(n):
                mean[j], std[j] = x0[j], prior_std[n]
    elif cfg.prior_relative_std > 0:
        for j, (n, spec) in enumerate(zip(names_global, _specs(names_global))):
            if n not in F.OFFSET_NAMES:
                mean[j] = x0[j]
                std[j] = cfg.prior_relative_std * max(abs(x0[j]), spec.scale)
    if np.isfinite(mean).any():
        pri = F.Prior(mean, std)
    return Problem(layout, list(trials), batch, device_names, part_names, participants, first,
                   F.to_unconstrained(x0, lo, hi) if u_start is None else np.asarray(u_start, float),
                   lo, hi, pri, residuals_fn, jacobians_fn, mode, cfg.fd_step, sim)


def run_fit(trials: list[RawTrial], cfg: FitConfig, *, base: P.Params | None = None,
            prior: P.Params | None = None, prior_std: dict[str, float] | None = None,
            participant_only: bool = False,
            checkpoint: Path | None = None, resume: bool = False, progress: bool | None = None,
            sim: Simulator | None = None, u_start: np.ndarray | None = None,
            _reuse: Problem | None = None) -> FitResult:
    """Fit the cohort's device parameters and every participant's parameters to the trials.

    ``prior``: a previous (cohort) fit; with ``participant_only`` the device
    parameters are fixed at its values and only the participant's are fitted
    (the new-patient workflow).  ``prior_std``: the cohort's spread per flat
    name; with it the fit is MAP with a Gaussian prior at the prior's values.
    """
    t_start = time.perf_counter()
    base = prior if prior is not None else (base or P.default_params())
    pb = build_problem(trials, cfg, base=base, prior=prior, prior_std=prior_std,
                       participant_only=participant_only, sim=sim, u_start=u_start, reuse=_reuse)
    layout, batch, lo, hi = pb.layout, pb.batch, pb.lo, pb.hi
    device_names, part_names, participants, first = pb.device_names, pb.part_names, pb.participants, pb.first
    u = pb.u0

    def evaluate(u, with_jacobian):
        return pb.evaluate(u, "recipe" if with_jacobian else None)

    lam, history, it0 = cfg.lambda0, [], 0
    if resume and checkpoint is not None and checkpoint.exists():
        ck = json.loads(checkpoint.read_text())
        if ck.get("labels") != layout.labels():
            raise FitError(f"{checkpoint}: the checkpoint belongs to a different problem; delete it or drop --resume")
        u, lam, history, it0 = np.array(ck["u"]), ck["lambda"], ck["history"], ck["iteration"]
        log.info("resuming from iteration %d (cost %.6g)", it0, history[-1])

    shooting_info = None
    if cfg.shooting_segments > 1 and not history:
        try:
            u, shooting_info = shooting.solve(pb, u, cfg.shooting_segments, cfg.shooting_iterations, cfg.tolerance,
                                              cfg.lambda0, cfg.max_step, cfg.fd_step)
        except ValueError as e:
            raise FitError(f"shooting_segments = {cfg.shooting_segments}: {e}; use fewer segments") from None
        log.info("multiple shooting: %d iterations, cost %.6g -> %.6g; single shooting from here",
                 shooting_info["iterations"], shooting_info["cost_history"][0], shooting_info["cost_history"][-1])

    r, J, r_t = evaluate(u, True)
    if not np.all(np.isfinite(r)):
        bad = [trials[i].trial_id for i in range(len(trials)) if not np.all(np.isfinite(r_t[i]))]
        raise FitError(f"the simulation diverged at the start values for trial(s) {bad}; "
                       "check the data (units, angles in rad) or start from a --prior")
    cost = 0.5 * float(r @ r)
    if not history:
        history = [cost]
    bar = _progress(cfg.max_iterations, progress)
    converged, n_fd, it, sane = False, 0, it0 - 1, _jacobian_check(J, cfg)
    if cfg.optimizer != "levenberg-marquardt":
        u, r, J, r_t, history, it, converged = _optax_minimize(pb, cfg, u, r, J, r_t, history, it0, bar, checkpoint)
        cost = 0.5 * float(r @ r)
    elif cfg.max_iterations > it0:
        def on_step(st):
            if checkpoint is not None:
                P.write_json_atomic(checkpoint, {"labels": layout.labels(), "u": st.u.tolist(), "lambda": st.lam,
                                                 "history": st.history, "iteration": it0 + st.iterations})
            bar(it0 + st.iterations, st.history[-1], st.lam)

        st = levenberg_marquardt(pb, cfg, u, r, J, r_t, iterations=cfg.max_iterations - it0, lam=lam,
                                 history=history, on_step=on_step)
        u, r, J, r_t, lam, history = st.u, st.r, st.J, st.r_t, st.lam, st.history
        converged, n_fd = st.converged, st.n_fd
        it, cost = it0 + st.iterations - 1, history[-1]
    bar(None, cost, lam)

    if cfg.reweight_channels:
        # Two-stage (feasible) weighted least squares: the recipe's noise levels are a guess; where the
        # residuals at the optimum say otherwise (model error counts as noise here), refit with the
        # levels they show, so that each group of channels weighs what it is worth and the intervals
        # carry the misfit.
        s_d, s_t = _noise_scale(r_t, batch)
        if max(abs(math.log(s_d)), abs(math.log(s_t))) > math.log(1.05):
            cfg2 = dataclasses.replace(cfg, reweight_channels=False, shooting_segments=1,
                                       displacement_noise_m=cfg.displacement_noise_m * max(s_d, 1.0),
                                       torque_noise_nm=cfg.torque_noise_nm * max(s_t, 1.0))
            if (cfg2.displacement_noise_m, cfg2.torque_noise_nm) != (cfg.displacement_noise_m, cfg.torque_noise_nm):
                log.info("reweighting: residuals at %.3g x (d) and %.3g x (T) the recipe's noise; continuing "
                         "with noise %.3g m and %.3g N*m", s_d, s_t, cfg2.displacement_noise_m, cfg2.torque_noise_nm)
                res = run_fit(trials, cfg2, base=base, prior=prior, prior_std=prior_std,
                              participant_only=participant_only, progress=progress, u_start=u, _reuse=pb)
                res.uncertainty.update(first_stage_cost_history=history, first_stage_iterations=it + 1 - it0,
                                       reweighted_noise={"displacement_m": cfg2.displacement_noise_m,
                                                         "torque_nm": cfg2.torque_noise_nm})
                if shooting_info is not None:
                    res.uncertainty["multiple_shooting"] = shooting_info
                res.iterations += it + 1 - it0
                res.wall_time_s = time.perf_counter() - t_start
                return res

    x = np.asarray(F.to_physical(u, lo, hi))
    if _guarded(pb, cfg) and (n_fd > 0 or not sane(J)):
        # The cost was rough somewhere on the way: the intervals use the slope at the scale of the
        # finite-difference step, not the exact derivative of one (possibly chaotic) trajectory.
        J = _fd_jacobian(pb, u)
        n_fd += 1
    cov_gn, s2 = F.covariance(J, r, layout.size)
    uncertainty = {"method": cfg.intervals, "residual_variance": s2, "jacobian": pb.jacobian_mode,
                   "fd_jacobians": n_fd}
    if shooting_info is not None:
        uncertainty["multiple_shooting"] = shooting_info
    if cfg.intervals == "hac":
        cov, info = F.covariance_hac(J, r, len(trials), int(batch.t_meas.shape[1]))
        uncertainty.update(hac_bandwidth_samples=info["bandwidth"],
                           sd_inflation_vs_gauss_newton=[float(v) for v in info["sd_inflation"]])
    else:
        cov = cov_gn
    if cfg.consider:
        shifts, c_labels, c_sds = consider_shifts(pb, u, cfg, converged, r, J)
        extra = 0.5 * shifts @ shifts.T
        dxdu_c = np.asarray(F.dphys_du(u, lo, hi))
        m = len(c_labels)
        uncertainty["considered"] = {
            "parameters": dict(zip(c_labels, c_sds)),
            "sd_inflation": [float(v) for v in np.sqrt(1.0 + np.diag(extra) / np.maximum(np.diag(cov), 1e-300))],
            "shift_per_sd": {lab: {"+1 sd": dict(zip(layout.labels(), (dxdu_c * shifts[:, j]).tolist())),
                                   "-1 sd": dict(zip(layout.labels(), (dxdu_c * shifts[:, m + j]).tolist()))}
                             for j, lab in enumerate(c_labels)}}
        cov = cov + extra
    ci = F.confidence_intervals(u, cov, lo, hi)
    uncertainty["ci95_relative_width"] = [float(v) for v in (ci[1] - ci[0]) / np.where(x == 0, 1.0, np.abs(x))]
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(sd, sd)
    dxdu = np.asarray(F.dphys_du(u, lo, hi))
    s, weak = F.identifiability(J / np.where(dxdu == 0, 1.0, dxdu)[None, :], layout.labels(), x)
    by_part = {}
    for k, pid in enumerate(participants):
        p0 = layout.n_device + k * layout.n_participant
        vals = {n: float(x[j]) for n, j in zip(device_names, range(layout.n_device))}
        vals.update({n: float(x[p0 + j]) for j, n in enumerate(part_names)})
        raw = first[pid]
        fixed = base if raw.base is None else P.Params(base.device, raw.base.participant)
        by_part[pid] = P.from_flat(vals, fixed)
    rms = _residual_rms(r_t, batch, cfg)
    return FitResult(layout, u, x, ci, cov, corr, history, it + 1 - it0 if history else 0, converged, rms,
                     weak, s, time.perf_counter() - t_start, by_part, r_t, trials, uncertainty)


def _optax_minimize(pb: Problem, cfg: FitConfig, u, r, J, r_t, history, it0, bar, checkpoint):
    """``cfg.optimizer`` of optax on the cost ``0.5 |r|^2``, gradient ``J^T r``; keeps the best point.

    Stops after ``cfg.max_iterations``, or when the best cost has not fallen by a relative
    ``cfg.tolerance`` in ``OPTAX_PATIENCE`` iterations (converged): a first-order method with a
    constant rate overshoots along stiff directions, so its cost rises for a while between gains.  A resumed fit restarts the optimiser's
    moments from zero (the checkpoint holds the point, not the optimiser state).
    Returns ``(u, r, J, r_by_trial, history, last iteration, converged)`` at the best point.
    """
    import optax
    opt = getattr(optax, cfg.optimizer)(cfg.learning_rate)
    state = opt.init(np.asarray(u))
    cost = best_cost = 0.5 * float(r @ r)
    best = (u, r, J, r_t)
    last_gain, converged, it = it0, False, it0
    for it in range(it0, cfg.max_iterations):
        updates, state = opt.update(J.T @ r, state, u)
        u = np.asarray(optax.apply_updates(u, updates), float)
        r, J, r_t = pb.evaluate(u, "recipe")
        cost = 0.5 * float(r @ r) if np.all(np.isfinite(r)) and np.all(np.isfinite(J)) else math.inf
        if not math.isfinite(cost):
            log.warning("iteration %d: the simulation diverged at the %s step; keeping the best point "
                        "(lower learning_rate)", it + 1, cfg.optimizer)
            break
        history.append(cost)
        if cost < best_cost * (1 - cfg.tolerance):
            last_gain = it
        if cost < best_cost:
            best_cost, best = cost, (u, r, J, r_t)
        if checkpoint is not None:
            P.write_json_atomic(checkpoint, {"labels": pb.layout.labels(), "u": best[0].tolist(),
                                             "lambda": cfg.lambda0, "history": history, "iteration": it + 1})
        bar(it + 1, cost, cfg.learning_rate)
        if it - last_gain >= OPTAX_PATIENCE:
            converged = True
            break
    u, r, J, r_t = best
    return u, r, J, r_t, history, it, converged


def _specs(names):
    out = []
    for n in names:
        out.append(P.Spec(-F.OFFSET_BOUND_S, F.OFFSET_BOUND_S, 0.01) if n in F.OFFSET_NAMES else P.specs_of([n])[0])
    return out


def _noise_scale(r_t: np.ndarray, batch: F.TrialData) -> tuple[float, float]:
    """RMS of the weighted residuals of the displacement and of the torque channels (1 = as assumed)."""
    n_t, m = batch.t_meas.shape
    rd = r_t[:, : m * 3].reshape(n_t, m, 3)[np.asarray(batch.d_weight) > 0]
    rt = r_t[:, m * 3:].reshape(n_t, m, 5)[np.asarray(batch.t_weight) > 0]
    return float(np.sqrt(np.mean(rd ** 2))), float(np.sqrt(np.mean(rt ** 2)))


def _residual_rms(r_t: np.ndarray, batch: F.TrialData, cfg: FitConfig) -> dict[str, float]:
    """RMS of the unweighted residuals per channel group over all trials (mm and N*m)."""
    n_t, m = batch.t_meas.shape
    rd = r_t[:, : m * 3].reshape(n_t, m, 3) * cfg.displacement_noise_m
    rt = r_t[:, m * 3:].reshape(n_t, m, 5) * cfg.torque_noise_nm
    wd = batch.d_weight > 0
    wt = batch.t_weight > 0
    out = {f"d{i + 1}_mm": float(np.sqrt(np.mean(rd[..., i][wd[..., i]] ** 2)) * 1e3) for i in range(3)}
    out.update({f"T{i + 1}_nm": float(np.sqrt(np.mean(rt[..., i][wt[..., i]] ** 2))) for i in range(5)})
    return out


def _progress(total: int, enabled: bool | None):
    """A tqdm bar on a terminal, plain log lines otherwise."""
    interactive = sys.stderr.isatty() if enabled is None else enabled
    if interactive:
        from tqdm import tqdm
        bar = tqdm(total=total, desc="fit", unit="it")

        def update(i, cost, lam):
            if i is None:
                bar.close()
                return
            bar.n = i
            bar.set_postfix(cost=f"{cost:.5g}", lam=f"{lam:.2g}")
            bar.refresh()
        return update

    def update(i, cost, lam):
        if i is not None:
            log.info("iteration %d: cost %.6g, lambda %.3g", i, cost, lam)
    return update


# ---------------------------------------------------------------------------
# Outputs

def results_document(result: FitResult, cfg: FitConfig) -> dict:
    """params.json: a complete parameter set (device + cohort-mean participant values) with 95 % CIs.

    ``trials`` holds the channel delays fitted per trial.

    ``parameters`` loads with ``params.load`` (extra keys are ignored there).
    ``participants`` holds each participant's fitted values and intervals,
    ``cohort`` the mean and spread of every participant parameter (the prior
    of the new-patient workflow), the rest is diagnostics.
    """
    lay = result.layout
    lo, hi = result.ci95
    labels = lay.labels()
    entry = lambda name, j: {"value": float(result.x[j]), "unit": _unit(name),
                             "ci95": [float(lo[j]), float(hi[j])]}
    per_part = {pid: {} for pid in lay.participants}
    per_trial = {tid: {} for tid in lay.trials}
    for j, lab in enumerate(labels):
        if "/" in lab:
            owner, name = lab.split("/", 1)
            (per_trial if name in F.OFFSET_NAMES else per_part)[owner][name] = entry(name, j)
    cohort = {}
    for name in lay.participant_names:
        vals = np.array([per_part[p][name]["value"] for p in lay.participants])
        cohort[name] = {"mean": float(vals.mean()), "std": float(vals.std(ddof=1)) if vals.size > 1 else None,
                        "unit": _unit(name)}
    first = result.params_by_participant[lay.participants[0]]
    mean_values = {n: c["mean"] for n, c in cohort.items()}
    complete = P.from_flat(mean_values, first) if len(lay.participants) > 1 else first
    params_out = {n: {"value": v, "unit": P.unit_of(n)} for n, v in P.to_flat(complete).items()}
    for j, lab in enumerate(labels):
        if "/" not in lab:
            params_out[lab] = entry(lab, j)
    if len(lay.participants) == 1:
        for name, e in per_part[lay.participants[0]].items():
            params_out[name] = e
    fitted = set(lay.device_names) | set(lay.participant_names)
    for n, e in params_out.items():
        e["fitted"] = n in fitted
    return {
        "format": P.FORMAT, "version": P.FORMAT_VERSION, "parameters": params_out,
        "participants": per_part, "cohort": cohort, "trials": per_trial,
        "diagnostics": {
            "iterations": result.iterations, "converged": result.converged,
            "cost_history": result.cost_history, "wall_time_s": result.wall_time_s,
            "residual_rms": result.residual_rms, "trials": [t.trial_id for t in result.trials],
            "uncertainty": result.uncertainty,
            "identifiability": {"singular_values": [float(s) for s in result.singular_values],
                                "weak_directions": result.identifiability},
            "config": dataclasses.asdict(cfg),
        },
    }


def _unit(name: str) -> str:
    return "s" if name in F.OFFSET_NAMES else P.unit_of(name)


def write_results(result: FitResult, cfg: FitConfig, out_dir: Path, *, overwrite: bool = False) -> dict:
    """Write params.json, one complete parameter file per participant, the fitted MJCF and the report."""
    from coexos_id.identify import report
    from coexos_id.model import build as model
    out_dir = Path(out_dir)
    target = out_dir / "params.json"
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists; pass --overwrite to replace it or choose another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = results_document(result, cfg)
    P.write_json_atomic(target, doc)
    paths = {"params": target}
    for pid, p in result.params_by_participant.items():
        f = out_dir / "participants" / f"{pid}.json"
        P.save(p, f, overwrite=True, extra={"participant": pid, "source": str(target)})
        paths[f"participant {pid}"] = f
    mjcf = out_dir / "fitted_scene.xml"
    model.export_mjcf(P.load(target), mjcf, overwrite=True)
    paths["mjcf"] = mjcf
    paths["report"] = report.write_report(result, cfg, out_dir / "report")
    return paths
