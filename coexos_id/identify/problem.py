"""A fit set up: trials from a dataset, prepared and padded into one batch, the unknowns, the objective.

:func:`build_problem` turns the trials and the recipe into a :class:`FitProblem`: the layout of
the unknowns, the batch of prepared trials (references for the drives, weighted targets), the
compiled residual and Jacobian functions, the start values, the bounds, the prior and the
simulation settings.  ``FitProblem.evaluate`` is the whole objective.
"""

from __future__ import annotations

import dataclasses
import logging

import jax
import numpy as np

from coexos_id.identify import jacobians, residuals
from coexos_id.identify.prepare import RawTrial, pad_batch, prepare
from coexos_id.identify.config import (
    COARSEST_RESOLVED_STEP_S,
    DEVICE_PREFIXES,
    DRIVE_FRICTION_LEFT_OUT,
    DRIVE_PARAMETERS_BEHIND_SENSOR,
    PARTICIPANT_PREFIXES,
    SETUP_PREFIXES,
    FitConfig,
    FitError,
    select_names,
)
from coexos_id.model import params
from coexos_id.physics.forces import SimConfig, default_sim_config
from coexos_id.physics.sim import Simulator

log = logging.getLogger(__package__)        # "coexos_id.identify"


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
        for c in trialio.REFERENCES:                  # the drives' logged reference, where the trial has it
            if c in tr.optional:
                cols[c] = np.asarray(tr.optional[c])
        cond = tr.info.condition()
        delays = (tr.info.delay_of("d3_m"), tr.info.delay_of("torque_R2_nm"))
        out.append(RawTrial(tr.info.id, tr.info.participant, cols, np.asarray(cond.lock), np.asarray(cond.strapped),
                            tr.info.experiment, bases[tr.info.participant], delays))
    return out


@dataclasses.dataclass
class FitProblem:
    """A fit set up: the layout, the padded trials, the compiled functions, the start and the prior.

    ``evaluate`` is the whole objective: the weighted residuals of every trial, the prior's rows,
    and (on request) their Jacobian with respect to the unconstrained unknowns ``u``.
    """
    layout: residuals.FitLayout
    trials: list[RawTrial]
    batch: residuals.TrialData
    base: params.Params           # the fixed parameters (each participant's set-up from their trials)
    first: dict                   # participant id -> one of their trials (its measured set-up)
    u0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    prior: residuals.GaussianPrior | None
    residuals_fn: object
    jacobians_fn: object
    jacobian_mode: str            # as resolved (jacobians.resolve_jacobian_mode)
    fd_step: float
    sim: Simulator
    sim_config: SimConfig
    engine: str = "mjx"            # "native" or "mjx" (physics.backend.resolve of the recipe's backend)

    def evaluate(self, u, jacobian: str | None = None):
        """``(r, J, r_by_trial)``; ``jacobian``: None, ``"recipe"`` (the recipe's mode) or ``"fd"``."""
        cols = [self.layout.trial_columns(i) for i in range(len(self.trials))]
        U = np.stack([u[c] for c in cols])
        r_t = np.asarray(self.residuals_fn(U, self.batch))
        J_t = None
        if jacobian == "recipe":
            J_t = np.asarray(self.jacobians_fn(U, self.batch))
        elif jacobian == "fd":
            J_t = jacobians.central_differences(self.residuals_fn, U, self.batch, self.fd_step)
        r, J = residuals.assemble(self.layout, r_t, J_t)
        if self.prior is not None:
            x = np.asarray(residuals.to_physical(u, self.lo, self.hi))
            r = np.concatenate([r, self.prior.residual(x)])
            if J is not None:
                J = np.concatenate([J, self.prior.jacobian(np.asarray(residuals.dphys_du(u, self.lo, self.hi)))])
        return r, J, r_t

    def evaluate_block(self, u, trials, free, jacobian: bool = False):
        """The objective of a block of the problem -> ``(r, J | None)``: the residuals of the trials
        ``trials`` (indices) and the prior's rows of the entries ``free`` (indices of ``u``), and their
        Jacobian with respect to ``u[free]`` alone (the recipe's mode; central differences take only the
        block's lanes).  The rest of ``u`` is held.  A participant's block (its entries and its trials'
        offsets, ``profile.participant_block``) is exact: no other trial sees its entries.  On MJX a
        block of another number of trials compiles anew."""
        trials, free = list(trials), np.asarray(free, int)
        views = [self.layout.trial_columns(i) for i in trials]
        U = np.stack([u[c] for c in views])
        sub = jax.tree.map(lambda a: np.asarray(a)[trials], self.batch)
        r_t = np.asarray(self.residuals_fn(U, sub))
        r, J = r_t.reshape(-1), None
        if jacobian:
            where = {g: j for j, g in enumerate(free)}
            local = sorted({k for view in views for k, g in enumerate(view) if g in where})
            J_t = np.asarray(self.jacobians_fn(U, sub, local))
            R = r_t.shape[1]
            J = np.zeros((r.size, free.size))
            for i, view in enumerate(views):
                for c, k in enumerate(local):
                    if view[k] in where:
                        J[i * R:(i + 1) * R, where[view[k]]] = J_t[i, :, c]
        if self.prior is not None:
            x = np.asarray(residuals.to_physical(u, self.lo, self.hi))[free]
            mean, std = self.prior.mean[free], self.prior.std[free]
            has = np.isfinite(mean)
            r = np.concatenate([r, ((x - mean) / std)[has]])
            if J is not None:
                dxdu = np.asarray(residuals.dphys_du(u, self.lo, self.hi))[free]
                Jp = np.zeros((int(has.sum()), free.size))
                Jp[np.arange(int(has.sum())), np.flatnonzero(has)] = (dxdu / std)[has]
                J = np.concatenate([J, Jp])
        return r, J

    def sensor_errors(self, u) -> tuple[np.ndarray, np.ndarray]:
        """The profiled sensor errors of every trial at ``u``: ``(gains (n_trials, 3), offsets (n_trials, 5))``.

        From one evaluation with the profiling off (the same program: ``sensor_model`` is data), whose
        weighted residuals give the simulated readings wherever a sample carries weight."""
        b = self.batch
        if b.sensor_model is None:
            return np.ones((len(self.trials), 3)), np.zeros((len(self.trials), 5))
        cols = [self.layout.trial_columns(i) for i in range(len(self.trials))]
        U = np.stack([u[c] for c in cols])
        r0 = np.asarray(self.residuals_fn(U, dataclasses.replace(b, sensor_model=np.zeros_like(b.sensor_model))))
        m = b.t_meas.shape[1]
        rd, rt = r0[:, :3 * m].reshape(-1, m, 3), r0[:, 3 * m:].reshape(-1, m, 5)
        unweight = lambda r, w: np.divide(r, w, out=np.zeros_like(r), where=w > 0)
        out = [residuals.sensor_errors(jax.tree.map(lambda a, i=i: np.asarray(a[i]), b),
                                       b.d_meas[i] + unweight(rd[i], b.d_weight[i]),
                                       b.t2_meas[i] + unweight(rt[i], b.t_weight[i]), np)
               for i in range(len(self.trials))]
        return np.stack([np.broadcast_to(g, (3,)) for g, _ in out]), np.stack([np.broadcast_to(o, (5,)) for _, o in out])

    def cost(self, u=None) -> float:
        """Half the sum of squares of the objective (no Jacobian); at the start values by default."""
        r = self.evaluate(self.u0 if u is None else u)[0]
        return 0.5 * float(r @ r)

    def with_fixed_shift(self, name: str, delta: float, mask=None) -> FitProblem:
        """This problem with the fixed parameter ``name`` moved by ``delta`` (in the trials where ``mask``;
        default all).  The fixed values are data of the batch, in its dtypes: nothing recompiles."""
        mask = [True] * len(self.trials) if mask is None else mask
        batch = self.batch
        bases = [jax.tree.map(lambda a, k=k: np.asarray(a[k]), batch.base) for k in range(len(mask))]
        bases = [params.with_values(b, (name,), np.array([params.to_flat(b)[name] + delta])) if m else b
                 for b, m in zip(bases, mask)]
        stacked = jax.tree.map(lambda old, *x: np.stack([np.asarray(v) for v in x]).astype(np.asarray(old).dtype),
                               batch.base, *bases)
        return dataclasses.replace(self, batch=dataclasses.replace(batch, base=stacked))

    def params_by_participant(self, x: np.ndarray) -> dict[str, params.Params]:
        """Each participant's complete parameter set at the physical values ``x`` of the unknowns."""
        lay = self.layout
        out = {}
        for k, pid in enumerate(lay.participants):
            p0 = lay.n_device + k * lay.n_participant
            vals = {n: float(x[j]) for j, n in enumerate(lay.device_names)}
            vals.update({n: float(x[p0 + j]) for j, n in enumerate(lay.participant_names)})
            out[pid] = params.from_flat(vals, self.first[pid].fixed_params(self.base))
        return out


def build_problem(trials: list[RawTrial], cfg: FitConfig, *, base: params.Params | None = None,
                  prior: params.Params | None = None, prior_std: dict[str, float] | None = None,
                  participant_only: bool = False, sim: Simulator | None = None,
                  u_start: np.ndarray | None = None, reuse: FitProblem | None = None,
                  torque_tare_nm: np.ndarray | None = None) -> FitProblem:
    """Everything the fit iterates on, from the trials and the recipe (arguments as ``run.run_fit``).

    ``u_start``: start from these unconstrained values instead of the base's (a continued fit).
    ``reuse``: a problem of the same trials and unknowns whose compiled functions, simulator and
    simulation settings serve here too (the weights are data, so a reweighted problem needs no new
    compile).  ``torque_tare_nm`` (n_trials, 5): each trial's torque-sensor offsets, out of the torque
    the drives' feed-forward reads (``prepare.prepare``).
    """
    if not trials:
        raise FitError("no trials to fit")
    base = prior if prior is not None else (base or params.default_params())
    layout = _layout(trials, cfg, participant_only)
    if cfg.x64 != bool(jax.config.jax_enable_x64):
        # The precision is a process setting; `coexos-id fit` sets it from the recipe before anything runs.
        log.warning("the fit recipe asks for %s but JAX runs in %s: call coexos_id.jaxsetup.configure(x64=%s) "
                    "before the first JAX computation (the command line does)",
                    "float64" if cfg.x64 else "float32", "float64" if jax.config.jax_enable_x64 else "float32",
                    cfg.x64)
    sim = reuse.sim if reuse is not None else (sim or Simulator("right", "male", cfg.substeps,
                                                                timestep=cfg.timestep_s))
    sim_cfg = reuse.sim_config if reuse is not None else default_sim_config()
    _check_recipe(cfg, layout, base, sim)
    tares = [None] * len(trials) if torque_tare_nm is None else list(torque_tare_nm)
    prepared = [prepare(t, sim, cfg.max_trial_s, base, sim_cfg if cfg.feedforward else None,
                        cfg.start_transient_s, tare, cfg.feedforward_torque_lowpass_hz,
                        cfg.feedforward_torque_delay, cfg.drive_reference == "logged", cfg.end_stop_window_s)
                for t, tare in zip(trials, tares)]
    batch = pad_batch([p for p, _ in prepared], [n for _, n in prepared], cfg)
    engine = jacobians.fit_engine(cfg.backend, cfg.jacobian)
    try:
        mode = jacobians.resolve_jacobian_mode(cfg.jacobian, engine)
    except ValueError as exc:
        raise FitError(f"fit recipe: {exc}") from None
    if reuse is not None and reuse.layout == layout and reuse.jacobian_mode == mode and reuse.engine == engine:
        residuals_fn, jacobians_fn = reuse.residuals_fn, reuse.jacobians_fn
    else:
        residuals_fn, jacobians_fn = jacobians.make_batch_functions(sim, layout, sim_cfg, mode, cfg.fd_step, engine)
    first = {t.participant: t for t in reversed(trials)}
    names = _global_names(layout)
    x0 = _start_values(trials, layout, base, prior, first)
    lo, hi = residuals.bounds(names)
    u0 = residuals.to_unconstrained(x0, lo, hi) if u_start is None else np.asarray(u_start, float)
    return FitProblem(layout, list(trials), batch, base, first, u0, lo, hi,
                      _gaussian_prior(names, x0, prior_std, cfg), residuals_fn, jacobians_fn, mode, cfg.fd_step,
                      sim, sim_cfg, engine)


def _layout(trials: list[RawTrial], cfg: FitConfig, participant_only: bool) -> residuals.FitLayout:
    """The unknowns: the recipe's device (unless ``participant_only``) and participant names, the delays."""
    device_names = () if participant_only else select_names(cfg.device, DEVICE_PREFIXES, "device")
    part_names = select_names(cfg.participant, PARTICIPANT_PREFIXES, "participant")
    part_names += tuple(n for n, _ in cfg.measured if n not in part_names)
    ids = [t.trial_id for t in trials]
    if len(set(ids)) != len(ids):
        raise FitError(f"trial ids must be unique, got {ids}")
    return residuals.FitLayout(device_names, part_names, tuple(dict.fromkeys(t.participant for t in trials)),
                               residuals.OFFSET_NAMES if cfg.fit_offsets else (), tuple(ids),
                               tuple(t.participant for t in trials))


def _check_recipe(cfg: FitConfig, layout: residuals.FitLayout, base: params.Params, sim: Simulator) -> None:
    """What the recipe asks that the model or the data refuse (FitError) or that deserves a warning."""
    if sim.dt > COARSEST_RESOLVED_STEP_S * (1 + 1e-9):
        log.warning("fit time step %.2g ms: above %.0f ms the sliders' stick-slip is not resolved (exact "
                    "Jacobians explode, the cost is rough, d3 is off by ~1 mm; fit/README.md 'Time step')",
                    sim.dt * 1e3, COARSEST_RESOLVED_STEP_S * 1e3)
    hidden = [n for n in layout.device_names
              if n.startswith("drives.") and n.endswith(DRIVE_PARAMETERS_BEHIND_SENSOR)]
    left_out = [n for n in hidden if n.endswith(DRIVE_FRICTION_LEFT_OUT)]
    if left_out and cfg.feedforward:
        raise FitError(f"{', '.join(left_out)}: with drive_feedforward the fit's drives carry no gear friction "
                       "(it acts behind the output torque sensors, and the feed-forward supplies what the "
                       "measured motion needed), so these cannot be fitted; drop them from the recipe's "
                       "`device` list, or simulate the drives from their logged reference (drive_reference = "
                       "\"logged\"), where their friction is in every simulated channel")
    if hidden and cfg.feedforward:
        log.warning("%s act between motor and output torque sensor: with drive_feedforward the simulated "
                    "channels do not depend on them (not identifiable; their intervals will say so). "
                    "Simulating the drives from their logged reference (drive_reference = \"logged\") "
                    "identifies them.", ", ".join(hidden))
    fitted = set(layout.device_names) | set(layout.participant_names)
    known = params.to_flat(base)
    for name, sd in cfg.consider:
        if name not in known:
            raise FitError(f"consider: unknown parameter {name!r} (`coexos-id params --list` lists the names)")
        if name in fitted:
            raise FitError(f"consider: {name} is fitted; only parameters held fixed can be considered")
        if name.startswith("drives.") and cfg.feedforward:
            raise FitError(f"consider: {name}: the drives' parameters enter the feed-forward built before the "
                           "fit and cannot be considered")
        if not sd > 0:
            raise FitError(f"consider: {name}: the standard deviation must be > 0, got {sd}")
    for name, sd in cfg.measured:
        if not name.startswith(SETUP_PREFIXES) or name not in known:
            raise FitError(f"measured: {name!r} is not a parameter of the participant's measured set-up; "
                           f"[fit.measured] takes the names starting with {', '.join(SETUP_PREFIXES)} that "
                           "`coexos-id params --list` lists")
        if not sd > 0:
            raise FitError(f"measured: {name}: the standard deviation must be > 0, got {sd}")
    if not 0.0 <= cfg.start_transient_s < 1.0:
        raise FitError(f"start_transient_s = {cfg.start_transient_s}: expected a few samples' worth, "
                       "0 <= start_transient_s < 1 s")
    if cfg.profile:
        from coexos_id.identify import profile      # checked here, not after hours of fitting
        profile.selected(cfg.profile, layout)
    if cfg.jacobian == "fd" and cfg.fd_step <= 0:
        raise FitError("jacobian = 'fd' needs fd_step > 0 (the central-difference step, unconstrained units)")


def _global_names(layout: residuals.FitLayout) -> list[str]:
    """The flat name of every entry of ``u`` (``FitLayout.labels`` without the owners)."""
    return ([*layout.device_names] + [n for _ in layout.participants for n in layout.participant_names]
            + [n for _ in layout.trials for n in layout.trial_param_names])


def _start_values(trials: list[RawTrial], layout: residuals.FitLayout, base: params.Params,
                  prior: params.Params | None, first: dict) -> np.ndarray:
    """Physical start values: the base (or prior) parameters, each participant's measured set-up, and the
    importer's delay estimates for the offsets."""
    x0 = [params.to_flat(base)[n] for n in layout.device_names]
    for pid in layout.participants:
        flat = params.to_flat(first[pid].fixed_params(base))
        if prior is not None:
            flat.update({k: v for k, v in params.to_flat(prior).items() if k.startswith(PARTICIPANT_PREFIXES)})
        x0 += [flat[n] for n in layout.participant_names]
    for t in trials:
        x0 += [t.delays_s[residuals.OFFSET_NAMES.index(n)] for n in layout.trial_param_names]
    return np.array(x0)


def _gaussian_prior(names: list[str], x0: np.ndarray, prior_std: dict[str, float] | None,
                    cfg: FitConfig) -> residuals.GaussianPrior | None:
    """The prior around the start values: the cohort's spread per name (``prior_std``), else the recipe's
    ``prior_relative_std`` of each value (of its typical scale where smaller); the measured set-up's
    entries (``[fit.measured]``) at their measurement error whatever else holds; None without any."""
    mean, std = np.full(x0.size, np.nan), np.full(x0.size, np.nan)
    if prior_std:
        for j, n in enumerate(names):
            if prior_std.get(n):
                mean[j], std[j] = x0[j], prior_std[n]
    elif cfg.prior_relative_std > 0:
        for j, n in enumerate(names):
            if n not in residuals.OFFSET_NAMES:
                mean[j] = x0[j]
                std[j] = cfg.prior_relative_std * max(abs(x0[j]), params.specs_of([n])[0].scale)
    measured = dict(cfg.measured)           # the set-up: at the participant's measured value, its error
    for j, n in enumerate(names):
        if n in measured:
            mean[j], std[j] = x0[j], measured[n]
    return residuals.GaussianPrior(mean, std) if np.isfinite(mean).any() else None
