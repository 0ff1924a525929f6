"""Table 2: the full coexos model (plugin) fitted by mujoco.sysid and by ``coexos-id fit`` (``plugin.py``).

* :func:`run_sysid`: one ``ModelSequences`` per trial (the condition -- locks, straps -- is part of
  the plugin's numeric field, so each trial has its spec), ``Parameter`` modifiers writing the plugin's
  slots (:func:`plugin.write_target`), sysid's ``build_residual_fn`` with a ``modify_residual`` that is
  the fit's residual (:func:`plugin.sysid_residual`), ``optimize(optimizer="mujoco")`` and
  ``calculate_intervals``.  sysid recompiles each trial's spec for every evaluated parameter set and
  rolls the finite-difference columns of one trial out as one ``mujoco.rollout`` call.
* :func:`run_coexos`: ``identify.run.run_fit`` on the raw trials (the whole ``coexos-id fit`` path:
  problem set-up, Levenberg-Marquardt, final Jacobian, intervals) with ``backend = "native"``.
"""

from __future__ import annotations

import time

import common
import numpy as np
import plugin as PL


def sysid_problem(trials, targets, x0, truth, nthread: int):
    """``(ParameterDict, residual_fn, counts)`` of mujoco.sysid for the :class:`plugin.SysidTrial` list."""
    model_modifier, _, parameter, residual, timeseries, trajectory = common.import_sysid()
    pd = parameter.ParameterDict()
    for tg, v0, vt, (lo, hi) in zip(targets, x0, truth, _bounds(targets)):
        pd.add(parameter.Parameter(tg.name, nominal=vt, min_value=lo, max_value=hi,
                                   modifier=lambda s, prm, _t=tg: PL.write_target(s, _t, prm.value[0])))
        pd[tg.name].value[:] = v0
    seqs, by_measured = [], {}
    for tr in trials:
        m = tr.spec.compile()
        meas = timeseries.TimeSeries.from_names(tr.t_meas, PL.measured_columns(m, tr), m)
        seqs.append(trajectory.ModelSequences(tr.name, tr.spec, tr.name, tr.initial_state,
                                              timeseries.TimeSeries(tr.ctrl_time_s, tr.ctrl), meas))
        by_measured[id(meas)] = tr
    counts = {"rollouts": 0}

    def modify_residual(params, pred, measured, model, return_pred_all, state=None, **kw):
        """sysid's hook for a residual of one rollout: the fit's (``plugin.sysid_residual``)."""
        tr = by_measured[id(measured)]
        counts["rollouts"] += 1
        r, sim = PL.sysid_residual(model, tr, pred.times, pred.data)
        full = np.array(measured.data)
        full[:, PL.sensor_columns(model)] = sim
        return r, timeseries.TimeSeries(measured.times, full, measured.signal_mapping), measured

    residual_fn = residual.build_residual_fn(
        models_sequences=seqs, build_model=model_modifier.apply_param_modifiers,
        modify_residual=modify_residual, n_threads=nthread, resample_true=False)
    return pd, residual_fn, counts


def _bounds(targets):
    from coexos_id.identify import residuals
    lo, hi = residuals.bounds([t.name for t in targets])
    return list(zip(lo, hi))


def run_sysid(pb, targets, x0, truth, nthread: int, max_iter: int) -> dict:
    """mujoco.sysid on the full model: set-up (specs, sequences) + optimisation + intervals, timed."""
    t_start = time.perf_counter()
    trials = PL.sysid_trials(pb, x0)
    pd, residual_fn, counts = sysid_problem(trials, targets, x0, truth, nthread)
    t_setup = time.perf_counter()
    out = common.sysid_optimize(pd, residual_fn, max_iter)
    out.update(wall_s=time.perf_counter() - t_start, setup_s=t_setup - t_start, n_threads=nthread,
               rollouts=counts["rollouts"], compiles=counts["rollouts"], residual="build_residual_fn + modify_residual (the fit's residual)")
    return out


def run_coexos(raw_trials, cfg, sim, u_start=None) -> dict:
    """``identify.run.run_fit`` (``coexos-id fit``) on the native engine (from ``u_start``, unconstrained, if
    given); rollouts counted."""
    from coexos_id.identify.run import run_fit
    from coexos_id.physics import backend
    counts = {"rollouts": 0, "calls": 0}
    lanes = backend.rollout_lanes

    def counted(sim_, ps, *a, **kw):
        counts["rollouts"] += len(ps)
        counts["calls"] += 1
        return lanes(sim_, ps, *a, **kw)

    backend.rollout_lanes = counted
    try:
        t_start = time.perf_counter()
        res = run_fit(raw_trials, cfg, progress=False, sim=sim, u_start=u_start)
        wall = time.perf_counter() - t_start
    finally:
        backend.rollout_lanes = lanes
    return {"x": np.asarray(res.x), "ci_lo": np.asarray(res.ci95[0]), "ci_hi": np.asarray(res.ci95[1]),
            "wall_s": wall, "optimize_s": np.nan, "iterations": res.iterations, "cost": res.cost_history[-1],
            "termination": "converged" if res.converged else "not converged", "rollouts": counts["rollouts"],
            "rollout_calls": counts["calls"], "compiles": 1, "engine": "native", "jacobian": f"central differences, step "
            f"{cfg.fd_step:g} (unconstrained)", "intervals": cfg.intervals}


def setup(seconds: float | None, max_iter: int, tolerance: float):
    """Simulator, truth, data, the fit problem, the targets, the start and the truth (physical, fitted order)."""
    import jax

    from coexos_id.identify import residuals
    from coexos_id.identify.problem import build_problem
    from coexos_id.model import params
    from coexos_id.physics.sim import Simulator
    cfg = PL.fit_config(max_iter, tolerance)
    sim = Simulator("right", "male", cfg.substeps, timestep=cfg.timestep_s)
    raw = PL.simulate_trials(sim, PL.truth_params(), seconds=seconds)
    pb = build_problem(raw, cfg, sim=sim)
    names = [lab.split("/")[-1] for lab in pb.layout.labels()]
    x0 = np.asarray(residuals.to_physical(pb.u0, pb.lo, pb.hi, np))
    flat = params.to_flat(PL.truth_params())
    x_truth = np.array([flat[n] for n in names])
    first = jax.tree.map(lambda a: np.asarray(a[0]), pb.batch)
    targets = PL.targets(names, first.base, first.cond, pb.sim_config, sim.sex)
    return cfg, sim, raw, pb, targets, x0, x_truth
