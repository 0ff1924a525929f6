"""Table 1's optional MJX row (``--mjx``): coexos-id's LM loop on the bare-MJCF problem simulated by MJX.

What this benchmark ran before the native engine (sessions 1-6): the six values written into
``jnt_stiffness``, ``dof_damping``, ``dof_frictionloss`` of the mjx.Model, a ``lax.scan`` of
``mjx.step``, and Jacobians by ``--jacobian``: ``vmap`` (jacfwd, vmapped over trials: accelerators),
``vmap-trials`` (vmap over trials, one JVP per column), ``loop`` (one compiled JVP per trial and
column: the CPU's exact mode), ``fd`` (central differences from the compiled residual), ``fd-batch``
(the 2n perturbed sets as lanes of one vmapped program); ``auto``: as ``coexos-id fit`` with
``backend = "mjx"``.  On this 2-core CPU it takes minutes (README, "MJX row").
"""

from __future__ import annotations

import time

import numpy as np
import problem as PB

MODES = ("auto", "vmap", "vmap-trials", "loop", "fd", "fd-batch")


def _residual_fn(model, specs):
    """``residual(u, mjx_model, qpos0, ctrl, meas, w)`` of one trial, traceable."""
    import jax
    from mujoco import mjx

    from coexos_id.identify import residuals
    lo = np.array([p.lo for p in specs])
    hi = np.array([p.hi for p in specs])
    jid = {j: model.joint(j).id for j in PB.FITTED_SLIDERS}
    sl_q = np.array([model.jnt_qposadr[jid[j]] for j in PB.FITTED_SLIDERS])
    col = {a: np.array([i for i, p in enumerate(specs) if p.attribute == a]) for a in PB.ATTRIBUTES}
    jnt = {a: np.array([jid[specs[i].joint] for i in col[a]]) for a in PB.ATTRIBUTES}
    dof = {a: np.array([model.jnt_dofadr[k] for k in jnt[a]]) for a in PB.ATTRIBUTES}

    def with_params(m, x):
        return m.replace(jnt_stiffness=m.jnt_stiffness.at[jnt["stiffness"]].set(x[col["stiffness"]]),
                         dof_damping=m.dof_damping.at[dof["damping"]].set(x[col["damping"]]),
                         dof_frictionloss=m.dof_frictionloss.at[dof["frictionloss"]].set(x[col["frictionloss"]]))

    def residual(u, m, qpos0, ctrl, meas, w):
        m = with_params(m, residuals.to_physical(u, lo, hi))
        d0 = mjx.make_data(m).replace(qpos=qpos0)

        def step(d, c):
            y = d.qpos[sl_q]            # what MuJoCo's jointpos sensor reports after this step
            return mjx.step(m, d.replace(ctrl=c)), y

        _, y = jax.lax.scan(step, d0, ctrl)
        return ((meas - y) * w).ravel()

    return residual, lo, hi


def _evaluator(mode, residual, ua, mx, data, n_trials, fd_step):
    """``evaluate(u, with_jac) -> (r, J | None)`` of ``mode`` over all trials (``data``: qpos0, ctrl, meas, w)."""
    import jax
    import jax.numpy as jnp
    fdt = ua.dtype
    over = (None, None, 0, 0, 0, 0)
    eye = np.eye(ua.size)
    jvp = lambda u, v, m, *a: jax.jvp(lambda z: residual(z, m, *a), (u,), (v,))
    one = lambda k: tuple(x[k] for x in data)
    if mode in ("vmap", "vmap-trials", "fd-batch"):
        res_c = jax.jit(jax.vmap(residual, in_axes=over)).lower(ua, mx, *data).compile()
        residual_all = lambda u: np.asarray(res_c(jnp.asarray(u, fdt), mx, *data), float).reshape(-1)
    else:
        res_1 = jax.jit(residual).lower(ua, mx, *one(0)).compile()
        residual_all = lambda u: np.concatenate([np.asarray(res_1(jnp.asarray(u, fdt), mx, *one(k)), float)
                                                 for k in range(n_trials)])
    if mode == "vmap":
        jac_c = jax.jit(jax.vmap(jax.jacfwd(residual), in_axes=over)).lower(ua, mx, *data).compile()
        jac = lambda u: np.asarray(jac_c(jnp.asarray(u, fdt), mx, *data), float).reshape(-1, ua.size)
    elif mode == "vmap-trials":
        jvp_c = jax.jit(jax.vmap(jvp, in_axes=(None,) + over)).lower(ua, ua, mx, *data).compile()
        jac = lambda u: np.stack([np.asarray(jvp_c(jnp.asarray(u, fdt), jnp.asarray(e, fdt), mx, *data)[1],
                                             float).reshape(-1) for e in eye], axis=-1)
    elif mode == "loop":
        jvp_c = jax.jit(jvp).lower(ua, ua, mx, *one(0)).compile()
        jac = lambda u: np.concatenate([np.stack([np.asarray(jvp_c(jnp.asarray(u, fdt), jnp.asarray(e, fdt), mx,
                                                                   *one(k))[1], float) for e in eye], axis=-1)
                                        for k in range(n_trials)])
    elif mode == "fd":
        jac = lambda u: np.stack([(residual_all(u + fd_step * e) - residual_all(u - fd_step * e)) / (2 * fd_step)
                                  for e in eye], axis=-1)
    elif mode == "fd-batch":
        over_trials = jax.vmap(residual, in_axes=over)
        lanes = jnp.asarray(np.concatenate([np.asarray(ua) + fd_step * eye, np.asarray(ua) - fd_step * eye]), fdt)
        fd_c = jax.jit(jax.vmap(over_trials, in_axes=(0, None, None, None, None, None))).lower(
            lanes, mx, *data).compile()

        def jac(u):
            U = np.concatenate([u + fd_step * eye, u - fd_step * eye])
            R = np.asarray(fd_c(jnp.asarray(U, fdt), mx, *data), float).reshape(2 * ua.size, -1)
            return ((R[:ua.size] - R[ua.size:]) / (2 * fd_step)).T
    else:
        raise SystemExit(f"error: --jacobian must be one of {MODES}, got {mode!r}")
    return lambda u, with_jac: (residual_all(u), jac(u) if with_jac else None)


def run_mjx(trials, specs, max_iter: int, mode: str, cost_rtol: float = 1e-6) -> dict:
    """The MJX row: compile, the package's LM loop, Gauss-Newton intervals (as Table 1's native row)."""
    import jax.numpy as jnp
    from mujoco import mjx

    from coexos_id.identify import jacobians, optimize, residuals, uncertainty
    from coexos_id.identify.config import FitConfig

    t_start = time.perf_counter()
    model = PB.bare_spec({p.name: p.initial for p in specs}).compile()
    residual, lo, hi = _residual_fn(model, specs)
    fdt = jnp.asarray(1.0).dtype            # float64 when x64 is on
    data = (jnp.asarray(np.stack([t.qpos0 for t in trials]), fdt),
            jnp.asarray(np.stack([t.ctrl[:-1] for t in trials]), fdt),
            jnp.asarray(np.stack([t.sensor for t in trials]), fdt),
            jnp.asarray(np.stack([PB.channel_weights(t) for t in trials]), fdt))
    u0 = residuals.to_unconstrained(np.array([p.initial for p in specs]), lo, hi)
    mode = jacobians.resolve_jacobian_mode("auto", "mjx") if mode == "auto" else mode
    evaluate = _evaluator(mode, residual, jnp.asarray(u0, fdt), mjx.put_model(model), data, len(trials),
                          FitConfig.fd_step)
    t_compiled = time.perf_counter()
    print(f"  coexos-id (MJX): compiled in {t_compiled - t_start:.1f} s ({mode})", flush=True)
    r, J = evaluate(u0, True)
    st = optimize.levenberg_marquardt(lambda u, j: (*evaluate(u, j), None), u0.copy(), r, J, None,
                                      optimize.LMOptions(max_iter, lambda0=1e-3, tolerance=cost_rtol, tries=12))
    t_opt = time.perf_counter()
    cov, _ = uncertainty.covariance(st.J, st.r, u0.size)
    ci_lo, ci_hi = uncertainty.confidence_intervals(st.u, cov, lo, hi)
    return {"x": np.asarray(residuals.to_physical(st.u, lo, hi, np)), "ci_lo": np.asarray(ci_lo),
            "ci_hi": np.asarray(ci_hi), "wall_s": time.perf_counter() - t_start,
            "setup_s": t_compiled - t_start, "optimize_s": t_opt - t_compiled, "iterations": st.iterations,
            "cost": st.history[-1], "termination": st.stop, "engine": "mjx", "jacobian": mode}
