"""The fitting driver: trials -> problem -> optimiser -> uncertainty -> :class:`~coexos_id.identify.results.FitResult`.

:func:`run_fit` runs the stages of a fit in order, each a function of its own:

1. start or resume (:func:`start_or_resume`, ``checkpoint.json``);
2. optionally, multiple shooting towards a better start (:func:`multiple_shooting`);
3. optimise: Levenberg-Marquardt or an optax optimiser, with progress and checkpoints (:func:`optimise`);
4. optionally, a second optimisation with the noise levels the residuals show
   (:func:`reweighted_config`) and the torque sensors' offsets out of the drives' feed-forward
   (:func:`feedforward_tare`);
5. uncertainty: the Jacobian for the intervals and the covariance the recipe asks for (:func:`covariance`);
6. consider: what the parameters held fixed add to it (:func:`consider`);
7. profile likelihood: the intervals of the parameters the recipe names (``profile.profile_intervals``);
8. package the result (:func:`package`).

The maths is in ``residuals.py``, ``optimize.py`` and ``uncertainty.py``; the files in ``results.py``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from coexos_id import fileio
from coexos_id.identify import optimize, profile, shooting, uncertainty
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.prepare import RawTrial
from coexos_id.identify.problem import FitProblem, build_problem
from coexos_id.identify.residuals import TrialData, dphys_du, to_physical
from coexos_id.identify.results import FitResult, chi_square_check, residual_rms, sensor_error_table
from coexos_id.model import params
from coexos_id.physics.sim import Simulator

log = logging.getLogger(__package__)        # "coexos_id.identify"


@dataclasses.dataclass(frozen=True)
class Start:
    """Where an optimisation starts: the unknowns, the damping, the costs so far and the iteration number."""
    u: np.ndarray
    lam: float
    history: list
    iteration: int


@dataclasses.dataclass
class Optimised:
    """What :func:`optimise` reached (``state``; ``state.aux`` the residuals by trial) and the Jacobian
    it started from (the reference of the guard's check at the end)."""
    state: optimize.OptimizerState
    J_start: np.ndarray


def run_fit(trials: list[RawTrial], cfg: FitConfig, *, base: params.Params | None = None,
            prior: params.Params | None = None, prior_std: dict[str, float] | None = None,
            participant_only: bool = False,
            checkpoint: Path | None = None, resume: bool = False, progress: bool | None = None,
            sim: Simulator | None = None, u_start: np.ndarray | None = None) -> FitResult:
    """Fit the cohort's device parameters and every participant's parameters to the trials.

    ``prior``: a previous (cohort) fit; with ``participant_only`` the device
    parameters are fixed at its values and only the participant's are fitted
    (the new-patient workflow).  ``prior_std``: the cohort's spread per flat
    name; with it the fit is MAP with a Gaussian prior at the prior's values.
    ``checkpoint``/``resume``: where progress is saved / continue from it; ``progress``: a bar
    (None: on a terminal); ``sim``: a simulator to reuse; ``u_start``: start values (unconstrained).
    """
    t_start = time.perf_counter()
    setup = {"base": base, "prior": prior, "prior_std": prior_std, "participant_only": participant_only}
    pb = build_problem(trials, cfg, **setup, sim=sim, u_start=u_start)
    start = start_or_resume(pb, cfg, checkpoint, resume)
    shooting_info = None
    if cfg.shooting_segments > 1 and not start.history:
        start, shooting_info = multiple_shooting(pb, cfg, start)
    fit = optimise(pb, cfg, start, checkpoint, progress)
    first_stage = None
    reweight = cfg.reweight_channels or cfg.estimate_displacement_noise or cfg.estimate_torque_noise
    cfg2 = reweighted_config(cfg, fit.state, pb.batch) if reweight else None
    tare = feedforward_tare(pb, cfg, fit.state.u)
    if cfg2 is not None or tare is not None:
        cfg2 = cfg2 or second_stage_config(cfg)
        first_stage, pb = fit, build_problem(trials, cfg2, **setup, u_start=fit.state.u, reuse=pb,
                                             torque_tare_nm=tare)
        fit = optimise(pb, cfg2, Start(pb.u0, cfg2.lambda0, [], 0), None, progress)
        cfg = cfg2
    J, n_fd = final_jacobian(pb, cfg, fit)
    cov, info = covariance(pb, cfg, fit.state, J, n_fd, shooting_info if first_stage is None else None)
    if cfg.consider:
        cov = consider(pb, cfg, fit.state, J, cov, info)
    profiled = {}
    if cfg.profile:
        profiled, info["profile"] = profile.profile_intervals(pb, cfg, fit.state.u, fit.state.r, J, cov)
    result = package(pb, cfg, fit.state, J, cov, info, profiled)
    if first_stage is not None:
        result.uncertainty.update(first_stage_cost_history=first_stage.state.history,
                                  first_stage_iterations=first_stage.state.iterations,
                                  reweighted_noise={"displacement_m": cfg.displacement_noise_m,
                                                    "torque_nm": cfg.torque_noise_nm},
                                  feedforward_torque_tare_nm=None if tare is None else tare.tolist())
        if shooting_info is not None:
            result.uncertainty["multiple_shooting"] = shooting_info
        result.iterations += first_stage.state.iterations
    result.wall_time_s = time.perf_counter() - t_start
    return result


def start_or_resume(pb: FitProblem, cfg: FitConfig, checkpoint: Path | None, resume: bool) -> Start:
    """The problem's start values, or where ``checkpoint`` left off (``resume``); a checkpoint of another
    problem is refused."""
    if not (resume and checkpoint is not None and checkpoint.exists()):
        return Start(pb.u0, cfg.lambda0, [], 0)
    ck = json.loads(checkpoint.read_text())
    if ck.get("labels") != pb.layout.labels():
        raise FitError(f"{checkpoint}: the checkpoint belongs to a different problem; delete it or drop --resume")
    made_at = ck.get("timestep_s", cfg.timestep_s)       # checkpoints before session 20 did not record it
    if not (isinstance(made_at, (int, float)) and math.isclose(made_at, cfg.timestep_s, rel_tol=1e-9)):
        raise FitError(f"{checkpoint}: the checkpoint was made at a step of {made_at} s and the recipe simulates at "
                       f"{cfg.timestep_s:g} s, so its costs are of another model; resume with the recipe it was made "
                       "with, or delete it to start again")
    lam = ck.get("lambda")
    if not (isinstance(lam, (int, float)) and math.isfinite(lam) and lam > 0):
        raise FitError(f"{checkpoint}: lambda = {lam!r} is not a positive number; delete it to start again, "
                       "or drop --resume")
    log.info("resuming from iteration %d (cost %.6g)", ck["iteration"], ck["history"][-1])
    return Start(np.array(ck["u"]), lam, ck["history"], ck["iteration"])


def multiple_shooting(pb: FitProblem, cfg: FitConfig, start: Start) -> tuple[Start, dict]:
    """The multiple-shooting stage (``shooting.solve``, ``cfg.shooting_segments`` per trial) -> a better start."""
    try:
        u, info = shooting.solve(pb, start.u, cfg.shooting_segments,
                                 optimize.fit_options(cfg, cfg.shooting_iterations), cfg.fd_step)
    except ValueError as e:
        raise FitError(f"shooting_segments = {cfg.shooting_segments}: {e}; use fewer segments") from None
    log.info("multiple shooting: %d iterations, cost %.6g -> %.6g; single shooting from here",
             info["iterations"], info["cost_history"][0], info["cost_history"][-1])
    return dataclasses.replace(start, u=u), info


def optimise(pb: FitProblem, cfg: FitConfig, start: Start, checkpoint: Path | None,
             progress: bool | None) -> Optimised:
    """``cfg.optimizer`` from ``start`` up to ``cfg.max_iterations`` (counted from the start's iteration),
    with the progress bar and a checkpoint after every step."""
    r, J, r_t = pb.evaluate(start.u, "recipe")
    if not np.all(np.isfinite(r)):
        bad = [pb.trials[i].trial_id for i in range(len(pb.trials)) if not np.all(np.isfinite(r_t[i]))]
        raise FitError(f"the simulation diverged at the start values for trial(s) {bad}; "
                       "check the data (units, angles in rad) or start from a --prior")
    history = start.history or [0.5 * float(r @ r)]
    bar = progress_bar(cfg.max_iterations, progress)
    it0, labels = start.iteration, pb.layout.labels()

    def save(u, lam, history, iteration):
        if checkpoint is not None:
            fileio.write_json_atomic(checkpoint, {"labels": labels, "u": u.tolist(), "lambda": lam,
                                                  "history": history, "iteration": iteration,
                                                  "timestep_s": cfg.timestep_s})

    if cfg.optimizer != "levenberg-marquardt":
        def on_optax_step(st):
            save(st.u, cfg.lambda0, st.history, it0 + st.iterations)
            bar(it0 + st.iterations, st.history[-1], cfg.learning_rate)

        st = optimize.optax_minimize(optimize.problem_objective(pb), start.u, r, J, r_t, optimizer=cfg.optimizer,
                                     learning_rate=cfg.learning_rate, iterations=cfg.max_iterations - it0,
                                     tolerance=cfg.tolerance, history=history, on_step=on_optax_step)
        lam = start.lam
    else:
        def on_lm_step(st):
            save(st.u, st.lam, st.history, it0 + st.iterations)
            bar(it0 + st.iterations, st.history[-1], st.lam)

        st = optimize.fit_levenberg_marquardt(pb, cfg, start.u, r, J, r_t, iterations=cfg.max_iterations - it0,
                                              lam=start.lam, history=history, on_step=on_lm_step)
        lam = st.lam
    bar(None, st.history[-1], lam)
    return Optimised(st, J)


def second_stage_config(cfg: FitConfig) -> FitConfig:
    """The recipe of a second stage: no further reweighting or noise estimation, single shooting."""
    return dataclasses.replace(cfg, reweight_channels=False, shooting_segments=1,
                               estimate_displacement_noise=False, estimate_torque_noise=False)


def reweighted_config(cfg: FitConfig, st: optimize.OptimizerState, batch: TrialData) -> FitConfig | None:
    """The recipe with the noise levels the residuals at ``st`` show, where they differ from the recipe's
    by more than 5 % (two-stage, feasible weighted least squares); None where it needs no second stage.

    The recipe's noise levels are a guess; where the residuals at the optimum say otherwise (model
    error counts as noise here), the refit weighs each group of channels at what it is worth and the
    intervals carry the misfit.  ``reweight_channels`` only raises a level (a stated level is a floor);
    an estimated one (``estimate_*_noise``: the recipe did not state it) follows the residuals both ways.
    """
    s_d, s_t = noise_scale(st.aux, batch)
    if max(abs(math.log(s_d)), abs(math.log(s_t))) <= math.log(1.05):
        return None
    scale = lambda s, estimated: s if estimated else (max(s, 1.0) if cfg.reweight_channels else 1.0)
    cfg2 = dataclasses.replace(second_stage_config(cfg),
                               displacement_noise_m=cfg.displacement_noise_m * scale(s_d, cfg.estimate_displacement_noise),
                               torque_noise_nm=cfg.torque_noise_nm * scale(s_t, cfg.estimate_torque_noise))
    if (cfg2.displacement_noise_m, cfg2.torque_noise_nm) == (cfg.displacement_noise_m, cfg.torque_noise_nm):
        return None
    log.info("reweighting: residuals at %.3g x (d) and %.3g x (T) the recipe's noise; continuing "
             "with noise %.3g m and %.3g N*m", s_d, s_t, cfg2.displacement_noise_m, cfg2.torque_noise_nm)
    return cfg2


def feedforward_tare(pb: FitProblem, cfg: FitConfig, u: np.ndarray) -> np.ndarray | None:
    """The torque-sensor offsets at ``u`` (n_trials, 5) for the drives' feed-forward of a second stage, or
    None where the fit profiles no offsets, has no feed-forward, or the offsets are below a tenth of the
    torque noise.

    The feed-forward reads the measured torque to rebuild the drives' tracking error; a sensor's offset
    in it is a torque no drive applied, which moves each simulated joint by offset / kp (about 1 mrad for
    0.15 N*m on R2) and the straps with it: on the recovery problem of ``tests/test_fit.py`` with sensor
    biases in the data the truth's cost was 190 above the noise (6,720 residuals); with the offsets of
    the first stage out of the feed-forward, 21 (fit/README.md, "Sensor errors").
    """
    if not (cfg.torque_offsets and cfg.feedforward):
        return None
    offsets = pb.sensor_errors(u)[1]
    return offsets if np.max(np.abs(offsets)) >= 0.1 * cfg.torque_noise_nm else None


def noise_scale(r_t: np.ndarray, batch: TrialData) -> tuple[float, float]:
    """RMS of the weighted residuals of the displacement and of the torque channels (1 = as assumed)."""
    n_t, m = batch.t_meas.shape
    rd = r_t[:, : m * 3].reshape(n_t, m, 3)[np.asarray(batch.d_weight) > 0]
    rt = r_t[:, m * 3:].reshape(n_t, m, 5)[np.asarray(batch.t_weight) > 0]
    return float(np.sqrt(np.mean(rd ** 2))), float(np.sqrt(np.mean(rt ** 2)))


def final_jacobian(pb: FitProblem, cfg: FitConfig, fit: Optimised) -> tuple[np.ndarray, int]:
    """The Jacobian the intervals use, and the number of central-difference Jacobians taken.

    Where the cost was rough somewhere on the way (the guard stepped in, or the last Jacobian is not
    sane), the intervals use the slope at the scale of the finite-difference step, not the exact
    derivative of one (possibly chaotic) trajectory.
    """
    st = fit.state
    guard = optimize.jacobian_guard(pb, cfg)
    if guard is not None and (st.n_fd > 0 or not guard.check(fit.J_start)(st.J)):
        return guard.fd_jacobian(st.u), st.n_fd + 1
    return st.J, st.n_fd


def covariance(pb: FitProblem, cfg: FitConfig, st: optimize.OptimizerState, J: np.ndarray, n_fd: int,
               shooting_info: dict | None) -> tuple[np.ndarray, dict]:
    """Covariance of ``u`` as the recipe asks (``intervals``), and the record of how it was made."""
    cov_gn, s2 = uncertainty.covariance(J, st.r, pb.layout.size)
    info = {"method": cfg.intervals, "residual_variance": s2, "jacobian": pb.jacobian_mode, "fd_jacobians": n_fd,
            "pattern_moves": st.n_pattern}
    if shooting_info is not None:
        info["multiple_shooting"] = shooting_info
    if cfg.intervals != "hac":
        return cov_gn, info
    cov, hac = uncertainty.covariance_hac(J, st.r, len(pb.trials), int(pb.batch.t_meas.shape[1]))
    info.update(hac_bandwidth_samples=hac["bandwidth"],
                sd_inflation_vs_gauss_newton=[float(v) for v in hac["sd_inflation"]])
    return cov, info


def consider(pb: FitProblem, cfg: FitConfig, st: optimize.OptimizerState, J: np.ndarray, cov: np.ndarray,
             info: dict) -> np.ndarray:
    """``cov`` with what the considered parameters (``[fit.consider]``) add; their record goes into ``info``."""
    extra, info["considered"] = uncertainty.consider_analysis(pb, st.u, cfg, st.converged, st.r, J, cov)
    return cov + extra


def package(pb: FitProblem, cfg: FitConfig, st: optimize.OptimizerState, J: np.ndarray, cov: np.ndarray,
            info: dict, profiled: dict[int, tuple[float, float]] | None = None) -> FitResult:
    """The result: values, 95 % intervals (the profile likelihood's where ``profiled`` has one: entry ->
    (lo, hi)), correlations, identifiability, residuals, each participant's set."""
    u = st.u
    x = np.asarray(to_physical(u, pb.lo, pb.hi))
    ci = tuple(np.array(c) for c in uncertainty.confidence_intervals(u, cov, pb.lo, pb.hi))
    for j, (lo, hi) in (profiled or {}).items():
        ci[0][j], ci[1][j] = lo, hi
    info["ci95_relative_width"] = [float(v) for v in (ci[1] - ci[0]) / np.where(x == 0, 1.0, np.abs(x))]
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    dxdu = np.asarray(dphys_du(u, pb.lo, pb.hi))
    s, weak = uncertainty.identifiability(J / np.where(dxdu == 0, 1.0, dxdu)[None, :], pb.layout.labels(), x)
    return FitResult(pb.layout, u, x, ci, cov, cov / np.outer(sd, sd), st.history, st.iterations, st.converged,
                     residual_rms(st.aux, pb.batch, cfg), weak, s, 0.0, pb.params_by_participant(x), st.aux,
                     pb.trials, info, sensor_error_table(pb.layout, *pb.sensor_errors(u), cfg),
                     chi_square_check(np.asarray(st.aux), pb.batch, pb.layout.size, cfg))


def progress_bar(total: int, enabled: bool | None):
    """``update(iteration, cost, lambda)`` (``iteration = None``: done): a tqdm bar on a terminal, plain log
    lines otherwise."""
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
