"""Table 1: the bare-MJCF problem (``problem.py``) fitted by mujoco.sysid and by coexos-id on C MuJoCo.

* :func:`run_sysid`: ``mujoco.sysid.optimize(optimizer="mujoco")`` -- forward differences, the
  MjSpec recompiled for every evaluated parameter set, every trial x column one lane of one
  ``mujoco.rollout`` call (``batched``) or ``build_residual_fn`` (one call per trial).
* :func:`run_coexos_native`: the package's Levenberg-Marquardt loop on the same objective, rolled
  out the way ``coexos-id fit`` rolls out on a CPU (``backend = "native"``): the parameter sets are
  written into pooled copies of one compiled model (``physics.backend.ModelPool``, no recompile),
  every (perturbed set, trial) is a lane of one ``mujoco.rollout`` call
  (``physics.native.engine.rollout_batch``), and the Jacobian is the fit's batched central
  differences (``identify.jacobians.central_differences_batched``, step ``FitConfig.fd_step`` in
  unconstrained units).
"""

from __future__ import annotations

import time

import common
import numpy as np
import problem as PB

from coexos_id.identify import jacobians, optimize, residuals, uncertainty
from coexos_id.physics import backend
from coexos_id.physics.native import engine


def run_sysid(trials, specs, nthread: int, max_iter: int, batched: bool) -> dict:
    model_modifier, _, parameter, residual, timeseries, trajectory = common.import_sysid()
    t_start = time.perf_counter()
    pd = parameter.ParameterDict()
    for p in specs:
        pd.add(parameter.Parameter(
            p.name, nominal=p.truth, min_value=p.lo, max_value=p.hi,
            modifier=lambda s, prm, _p=p: PB.set_attribute(s, _p.joint, _p.attribute, prm.value[0])))
        pd[p.name].value[:] = p.initial
    spec = PB.bare_spec({p.name: p.initial for p in specs})
    model0 = spec.compile()
    compiles = [0]

    def build(prm, _spec=spec):
        """sysid's default build (``apply_param_modifiers``: modifiers, then ``spec.compile()``), counted."""
        compiles[0] += 1
        return model_modifier.apply_param_modifiers(prm, _spec)

    ms = trajectory.ModelSequences(
        "coexos_bare", spec, [t.name for t in trials], [t.initial_state for t in trials],
        [timeseries.TimeSeries(t.time_s, t.ctrl) for t in trials],
        [timeseries.TimeSeries.from_names(t.sensor_time_s, t.sensor, model0) for t in trials])
    if batched:
        # All trials share one model: roll every trial (and every finite-difference column)
        # out in one multithreaded mujoco.rollout call (model_residual on the list).
        def residual_fn(x, params, **kw):
            res = residual.model_residual(
                x, params, build, ms.measured_rollout, n_threads=nthread, **kw)
            r = res[0]
            if np.ndim(x) > 1:
                # (R, n_fd * n_trials), columns fd-major -> (n_trials * R, n_fd), like the 1-D layout.
                n_fd, n_tr = x.shape[1], len(ms.measured_rollout)
                r = r.reshape(r.shape[0], n_fd, n_tr).transpose(2, 0, 1).reshape(n_tr * r.shape[0], n_fd)
            return [r], res[1], res[2]
    else:
        # build_residual_fn: one model_residual call per trial (FD columns in parallel).
        residual_fn = residual.build_residual_fn(models_sequences=[ms], n_threads=nthread,
                                                 build_model=lambda prm, s: build(prm, s))
    t_setup = time.perf_counter()
    out = common.sysid_optimize(pd, residual_fn, max_iter)
    out.update(wall_s=time.perf_counter() - t_start, setup_s=t_setup - t_start, n_threads=nthread,
               compiles=compiles[0], rollouts=compiles[0] * (len(trials) if batched else 1),
               residual="model_residual (batched)" if batched else "build_residual_fn")
    return out


class BareLanes:
    """``lanes(U (L, n_trials, k)) -> (L, n_trials, R)``: the weighted residuals of L parameter sets x trials.

    Physical values ``residuals.to_physical(U)`` are written into ``jnt_stiffness``, ``dof_damping``
    and ``dof_frictionloss`` of pooled model copies; all L x n_trials lanes run as one
    ``engine.rollout_batch`` call on ``nthread`` threads.  ``calls`` / ``rollouts`` count the work.
    """

    def __init__(self, trials, specs, nthread: int):
        model = PB.bare_spec({p.name: p.initial for p in specs}).compile()   # the one compile
        self.pool = backend.ModelPool("right", float(model.opt.timestep), template=model)
        self.nthread = nthread
        self.lo = np.array([p.lo for p in specs])
        self.hi = np.array([p.hi for p in specs])
        field = {"stiffness": "jnt_stiffness", "damping": "dof_damping", "frictionloss": "dof_frictionloss"}
        self.where = []
        for p in specs:
            j = model.joint(p.joint)
            self.where.append((field[p.attribute], int(j.id if p.attribute == "stiffness" else j.dofadr[0])))
        self.z0 = np.stack([t.initial_state for t in trials])
        self.ctrl = np.stack([t.ctrl[:-1] for t in trials])
        self.meas = np.stack([t.sensor for t in trials])
        self.w = np.stack([PB.channel_weights(t) for t in trials])
        self.calls = self.rollouts = 0

    def __call__(self, U, trials=None) -> np.ndarray:
        U = np.asarray(U, float)
        n_l, n_t = U.shape[:2]
        X = residuals.to_physical(U, self.lo, self.hi, np)
        models = self.pool.take(n_l * n_t)
        for lane in range(n_l * n_t):
            for k, (field, i) in enumerate(self.where):
                getattr(models[lane], field)[i] = X[lane // n_t, lane % n_t, k]
        _, sens = engine.rollout_batch(models, np.tile(self.z0, (n_l, 1)), np.tile(self.ctrl, (n_l, 1, 1)),
                                       nthread=self.nthread, data=self.pool.datas(self.nthread))
        self.calls += 1
        self.rollouts += n_l * n_t
        r = (self.meas[None] - sens.reshape((n_l,) + self.meas.shape)) * self.w[None, :, None, :]
        return r.reshape(n_l, n_t, -1)


def forward_differences(lanes, U, r: np.ndarray, step: float) -> np.ndarray:
    """``(n_trials, R, k)`` forward differences, all k perturbed sets as lanes of one call (``r``: at ``U``)."""
    k = U.shape[1]
    R = np.asarray(lanes(U[None] + step * np.eye(k)[:, None, :]))
    return np.stack([(R[j] - r) / step for j in range(k)], axis=-1)


def run_coexos_native(trials, specs, nthread: int, max_iter: int, cost_rtol: float, fd_step: float,
                      scheme: str = "central") -> dict:
    """The package's LM loop, native rollouts, central differences (module docstring); 95 % intervals from
    ``uncertainty.covariance`` + ``confidence_intervals`` (Gauss-Newton, as mujoco.sysid's).

    ``scheme = "forward"``: forward differences instead (k lanes per Jacobian, as mujoco.sysid's; not what
    ``coexos-id fit`` does) -- an experiment, labelled as such in the report.
    """
    t_start = time.perf_counter()
    lanes = BareLanes(trials, specs, nthread)
    n_t, n = len(trials), len(specs)
    last = {}              # the residual of the last point evaluated: the LM's accepted step is its centre

    def objective(u, with_jac):
        U = np.tile(u, (n_t, 1))
        key = u.tobytes()
        r = last[key] if key in last else lanes(U[None])[0].reshape(-1)
        last.clear()
        last[key] = r
        if not with_jac:
            return r, None, None
        if scheme == "forward":
            J = forward_differences(lanes, U, r.reshape(n_t, -1), fd_step)
        else:
            J = jacobians.central_differences_batched(lanes, U, None, fd_step)    # (n_t, R, n)
        return r, J.reshape(-1, n), None

    u0 = residuals.to_unconstrained(np.array([p.initial for p in specs]), lanes.lo, lanes.hi)
    t_setup = time.perf_counter()
    r, J, _ = objective(u0, True)
    st = optimize.levenberg_marquardt(objective, u0.copy(), r, J, None,
                                      optimize.LMOptions(max_iter, lambda0=1e-3, tolerance=cost_rtol, tries=12))
    t_opt = time.perf_counter()
    cov, _ = uncertainty.covariance(st.J, st.r, n)
    ci_lo, ci_hi = uncertainty.confidence_intervals(st.u, cov, lanes.lo, lanes.hi)
    t_end = time.perf_counter()
    return {"x": np.asarray(residuals.to_physical(st.u, lanes.lo, lanes.hi, np)), "ci_lo": np.asarray(ci_lo),
            "ci_hi": np.asarray(ci_hi), "wall_s": t_end - t_start, "setup_s": t_setup - t_start,
            "optimize_s": t_opt - t_setup, "intervals_s": t_end - t_opt, "iterations": st.iterations,
            "cost": st.history[-1], "termination": st.stop, "rollout_calls": lanes.calls,
            "rollouts": lanes.rollouts, "compiles": 1, "n_threads": nthread,
            "engine": "native (C MuJoCo, pooled models)",
            "jacobian": f"{scheme} differences, step {fd_step:g} (unconstrained)"}
