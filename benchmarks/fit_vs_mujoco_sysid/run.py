"""coexos-id against mujoco.sysid on one identification problem, in one process.

    .venv/bin/python benchmarks/fit_vs_mujoco_sysid/run.py [--participants 1] [--horizon-s 1.5]
        [--json results.json] [--overwrite]

The problem (``problem.py``): stiffness, damping and frictionloss of the P3 and
P4 sliders of a bare-MJCF Co-Exos (exoskeleton + cuff payloads, position-driven
R1-R5 on the paper-like elevation motion), data simulated by C MuJoCo from a
known truth plus sensor noise, N participants (trials) sharing the parameters.
Both tools start from the same guess inside the same bounds and minimise the
same weighted least-squares objective (mujoco.sysid's default: each sensor
column of each trial divided by its measured norm / sqrt(2)):

* mujoco.sysid: ``optimize(..., optimizer="mujoco")`` -- box-constrained
  Gauss-Newton with finite-difference Jacobians from ``mujoco.rollout`` on all
  CPU cores; 95 % intervals from ``calculate_intervals``.
* coexos-id: the package's Levenberg-Marquardt loop (``coexos_id.identify.optimize.levenberg_marquardt``,
  the one ``coexos-id fit`` runs) with exact forward-mode Jacobians through MJX (the values written
  into the mjx.Model), bounds through ``residuals.to_physical``; 95 % intervals from
  ``uncertainty.covariance`` / ``uncertainty.confidence_intervals``.  On a GPU the trials are vmapped;
  on a CPU a loop over trials and Jacobian columns (as ``residuals.make_batch_functions``).

Prints machine info, both tools' wall time, per-parameter relative error, the
intervals, and the ratios; ``--json FILE`` writes the same as JSON.
"""

from __future__ import annotations

import argparse
import io
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent.parent))

import problem as PB

# ---------------------------------------------------------------------------
# Machine

def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    import jax
    import mujoco
    dev = jax.devices()[0]
    return {"cpu_model": cpu, "cpu_count": os.cpu_count(), "cpu_usable": usable,
            "loadavg_1_5_15": [round(x, 2) for x in os.getloadavg()],
            "jax_backend": jax.default_backend(), "device_kind": getattr(dev, "device_kind", str(dev)),
            "python": platform.python_version(), "jax": jax.__version__, "mujoco": mujoco.__version__,
            "x64": str(jax.numpy.asarray(1.0).dtype) == "float64"}


# ---------------------------------------------------------------------------
# mujoco.sysid

def import_sysid():
    """The parts of mujoco.sysid used here (needs absl-py, colorama, tabulate, PyYAML; not imageio/plotly/jinja2)."""
    try:
        from mujoco.sysid._src import (
            model_modifier,
            optimize,
            parameter,
            residual,
            timeseries,
            trajectory,
        )
    except ModuleNotFoundError as e:
        raise SystemExit(f"error: mujoco.sysid needs {e.name!r}: install the 'bench' extra "
                         "(pip install -e '.[bench]') or absl-py colorama tabulate PyYAML") from None
    return model_modifier, optimize, parameter, residual, timeseries, trajectory


def run_sysid(trials, specs, nthread: int, max_iter: int, batched: bool) -> dict:
    model_modifier, optimize, parameter, residual, timeseries, trajectory = import_sysid()
    t_start = time.perf_counter()
    pd = parameter.ParameterDict()
    for p in specs:
        pd.add(parameter.Parameter(
            p.name, nominal=p.truth, min_value=p.lo, max_value=p.hi,
            modifier=lambda s, prm, _p=p: PB.set_attribute(s, _p.joint, _p.attribute, prm.value[0])))
        pd[p.name].value[:] = p.initial
    spec = PB.bare_spec({p.name: p.initial for p in specs})
    model0 = spec.compile()
    ms = trajectory.ModelSequences(
        "coexos_bare", spec, [t.name for t in trials], [t.initial_state for t in trials],
        [timeseries.TimeSeries(t.time_s, t.ctrl) for t in trials],
        [timeseries.TimeSeries.from_names(t.sensor_time_s, t.sensor, model0) for t in trials])
    if batched:
        # All trials share one model: roll every trial (and every finite-difference column)
        # out in one multithreaded mujoco.rollout call (model_residual on the list).
        def residual_fn(x, params, **kw):
            res = residual.model_residual(
                x, params, lambda prm: model_modifier.apply_param_modifiers(prm, spec),
                ms.measured_rollout, n_threads=nthread, **kw)
            r = res[0]
            if np.ndim(x) > 1:
                # (R, n_fd * n_trials), columns fd-major -> (n_trials * R, n_fd), like the 1-D layout.
                n_fd, n_tr = x.shape[1], len(ms.measured_rollout)
                r = r.reshape(r.shape[0], n_fd, n_tr).transpose(2, 0, 1).reshape(n_tr * r.shape[0], n_fd)
            return [r], res[1], res[2]
    else:
        # build_residual_fn: one model_residual call per trial (FD columns in parallel).
        residual_fn = residual.build_residual_fn(models_sequences=[ms], n_threads=nthread)
    t_setup = time.perf_counter()
    log = io.StringIO()
    opt_params, result = optimize.optimize(pd, residual_fn, optimizer="mujoco", verbose=False,
                                           max_iters=max_iter, output=log)
    x = opt_params.as_vector()
    t_opt = time.perf_counter()
    r_star = residual_fn(x, opt_params)[0]
    _, half = optimize.calculate_intervals(r_star, result.jac)
    t_end = time.perf_counter()
    r = np.concatenate(r_star)
    lines = [ln for ln in log.getvalue().splitlines() if ln.startswith("iter")]
    term = [ln for ln in log.getvalue().splitlines() if ln.startswith("Terminated")]
    return {"x": x, "ci_lo": x - half, "ci_hi": x + half, "wall_s": t_end - t_start,
            "setup_s": t_setup - t_start, "optimize_s": t_opt - t_setup, "intervals_s": t_end - t_opt,
            "iterations": len(lines), "cost": float(0.5 * r @ r), "termination": term[0] if term else "",
            "n_threads": nthread, "residual": "model_residual (batched)" if batched else "build_residual_fn"}


# ---------------------------------------------------------------------------
# coexos-id

def run_coexos(trials, specs, max_iter: int, mode: str, cost_rtol: float = 1e-6) -> dict:
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from coexos_id.identify import optimize, residuals, uncertainty
    from coexos_id.identify.config import FitConfig

    t_start = time.perf_counter()
    model = PB.bare_spec({p.name: p.initial for p in specs}).compile()
    mx = mjx.put_model(model)
    fdt = jnp.asarray(1.0).dtype            # float64 when x64 is on
    lo = np.array([p.lo for p in specs])
    hi = np.array([p.hi for p in specs])
    jid = {j: model.joint(j).id for j in PB.FITTED_SLIDERS}
    sl_q = np.array([model.jnt_qposadr[jid[j]] for j in PB.FITTED_SLIDERS])
    col = {a: [i for i, p in enumerate(specs) if p.attribute == a] for a in PB.ATTRIBUTES}
    jnt = {a: np.array([jid[specs[i].joint] for i in col[a]]) for a in PB.ATTRIBUTES}
    dof = {a: np.array([model.jnt_dofadr[k] for k in jnt[a]]) for a in PB.ATTRIBUTES}

    def with_params(m, x):
        """Write the identified slider attributes (physical, (6,)) into an mjx.Model."""
        return m.replace(jnt_stiffness=m.jnt_stiffness.at[jnt["stiffness"]].set(x[np.array(col["stiffness"])]),
                         dof_damping=m.dof_damping.at[dof["damping"]].set(x[np.array(col["damping"])]),
                         dof_frictionloss=m.dof_frictionloss.at[dof["frictionloss"]].set(
                             x[np.array(col["frictionloss"])]))

    def residual(u, m, qpos0, ctrl, meas, w):
        """(T-1)*2 weighted residuals of one trial: simulated minus measured P3/P4 [m] * w."""
        m = with_params(m, residuals.to_physical(u, lo, hi))
        d0 = mjx.make_data(m).replace(qpos=qpos0)

        def step(d, c):
            y = d.qpos[sl_q]            # what MuJoCo's jointpos sensor reports after this step
            return mjx.step(m, d.replace(ctrl=c)), y

        _, y = jax.lax.scan(step, d0, ctrl)
        return ((y - meas) * w).ravel()

    qpos0 = jnp.asarray(np.stack([t.qpos0 for t in trials]), fdt)
    ctrl = jnp.asarray(np.stack([t.ctrl[:-1] for t in trials]), fdt)
    meas = jnp.asarray(np.stack([t.sensor for t in trials]), fdt)
    w = jnp.asarray(np.stack([PB.channel_weights(t) for t in trials]), fdt)
    u0 = residuals.to_unconstrained(np.array([p.initial for p in specs]), lo, hi)
    n = u0.size
    if mode == "auto":
        mode = residuals.resolve_jacobian_mode("auto")          # as coexos-id fit: fd on a CPU, vmap otherwise
    ua = jnp.asarray(u0, fdt)
    if mode == "vmap":
        # One program each over all trials (and the n JVP columns): for accelerators.
        res_c = jax.jit(jax.vmap(residual, in_axes=(None, None, 0, 0, 0, 0))).lower(
            ua, mx, qpos0, ctrl, meas, w).compile()
        jac_c = jax.jit(jax.vmap(jax.jacfwd(residual), in_axes=(None, None, 0, 0, 0, 0))).lower(
            ua, mx, qpos0, ctrl, meas, w).compile()

        def evaluate(u, with_jac):
            u = jnp.asarray(u, fdt)
            r = np.asarray(res_c(u, mx, qpos0, ctrl, meas, w), float).reshape(-1)
            if not with_jac:
                return r, None
            return r, np.asarray(jac_c(u, mx, qpos0, ctrl, meas, w), float).reshape(-1, n)
    elif mode == "vmap-trials":
        # vmap over trials, one compiled JVP per Jacobian column (no tangent batch).
        over = (None, None, None, 0, 0, 0, 0)
        res_c = jax.jit(jax.vmap(residual, in_axes=over[1:])).lower(ua, mx, qpos0, ctrl, meas, w).compile()
        jvp = lambda u, v, m, *a: jax.jvp(lambda z: residual(z, m, *a), (u,), (v,))
        jvp_c = jax.jit(jax.vmap(jvp, in_axes=over)).lower(ua, ua, mx, qpos0, ctrl, meas, w).compile()
        eye = np.eye(n)

        def evaluate(u, with_jac):
            u = jnp.asarray(u, fdt)
            if not with_jac:
                return np.asarray(res_c(u, mx, qpos0, ctrl, meas, w), float).reshape(-1), None
            cols = [jvp_c(u, jnp.asarray(eye[i], fdt), mx, qpos0, ctrl, meas, w) for i in range(n)]
            return (np.asarray(cols[0][0], float).reshape(-1),
                    np.stack([np.asarray(c[1], float).reshape(-1) for c in cols], axis=-1))
    elif mode == "loop":
        # One compiled residual and one compiled JVP, called per trial and per column (CPU).
        args1 = (qpos0[0], ctrl[0], meas[0], w[0])
        res_c = jax.jit(residual).lower(ua, mx, *args1).compile()
        jvp = lambda u, v, m, *a: jax.jvp(lambda z: residual(z, m, *a), (u,), (v,))
        jvp_c = jax.jit(jvp).lower(ua, ua, mx, *args1).compile()
        eye = np.eye(n)

        def evaluate(u, with_jac):
            u = jnp.asarray(u, fdt)
            rs, js = [], []
            for k in range(len(trials)):
                a = (qpos0[k], ctrl[k], meas[k], w[k])
                if not with_jac:
                    rs.append(np.asarray(res_c(u, mx, *a), float))
                    continue
                cols = [jvp_c(u, jnp.asarray(eye[i], fdt), mx, *a) for i in range(n)]
                rs.append(np.asarray(cols[0][0], float))
                js.append(np.stack([np.asarray(c[1], float) for c in cols], axis=-1))
            return np.concatenate(rs), (np.concatenate(js) if with_jac else None)
    elif mode == "fd":
        # Central differences from the compiled residual alone (as `jacobian = "fd"` of coexos-id fit):
        # vmapped over trials on an accelerator, a loop over trials on a CPU; 2n residual calls.
        h = FitConfig.fd_step
        on_cpu = jax.default_backend() == "cpu"
        if on_cpu:
            args1 = (qpos0[0], ctrl[0], meas[0], w[0])
            res_c = jax.jit(residual).lower(ua, mx, *args1).compile()
        else:
            res_c = jax.jit(jax.vmap(residual, in_axes=(None, None, 0, 0, 0, 0))).lower(
                ua, mx, qpos0, ctrl, meas, w).compile()

        def residual_all(u):
            u = jnp.asarray(u, fdt)
            if not on_cpu:
                return np.asarray(res_c(u, mx, qpos0, ctrl, meas, w), float).reshape(-1)
            return np.concatenate([np.asarray(res_c(u, mx, qpos0[k], ctrl[k], meas[k], w[k]), float)
                                   for k in range(len(trials))])

        def evaluate(u, with_jac):
            r = residual_all(u)
            if not with_jac:
                return r, None
            eye = h * np.eye(n)
            return r, np.stack([(residual_all(u + eye[i]) - residual_all(u - eye[i])) / (2 * h)
                                for i in range(n)], axis=-1)
    elif mode == "fd-batch":
        # Central differences as ONE batched program: the 2n perturbed parameter sets x all trials are
        # lanes of a vmap (on a CPU MJX is dispatch-bound at batch 1: batching is ~25x the throughput).
        h = FitConfig.fd_step
        over_trials = jax.vmap(residual, in_axes=(None, None, 0, 0, 0, 0))
        res_c = jax.jit(over_trials).lower(ua, mx, qpos0, ctrl, meas, w).compile()
        lanes = jnp.asarray(np.concatenate([u0 + h * np.eye(n), u0 - h * np.eye(n)]), fdt)
        fd_c = jax.jit(jax.vmap(over_trials, in_axes=(0, None, None, None, None, None))).lower(
            lanes, mx, qpos0, ctrl, meas, w).compile()

        def evaluate(u, with_jac):
            r = np.asarray(res_c(jnp.asarray(u, fdt), mx, qpos0, ctrl, meas, w), float).reshape(-1)
            if not with_jac:
                return r, None
            U = np.concatenate([u + h * np.eye(n), u - h * np.eye(n)])
            R = np.asarray(fd_c(jnp.asarray(U, fdt), mx, qpos0, ctrl, meas, w), float).reshape(2 * n, -1)
            return r, ((R[:n] - R[n:]) / (2 * h)).T
    else:
        raise SystemExit(f"error: --jacobian must be auto, vmap, vmap-trials, loop, fd or fd-batch, got {mode!r}")
    t_compiled = time.perf_counter()
    print(f"  coexos-id: compiled in {t_compiled - t_start:.1f} s ({mode})", flush=True)

    # The package's Levenberg-Marquardt loop on u (unconstrained): lambda from 1e-3, x4 up to 12 times
    # per iteration, /3 after a step, no step limit; stops when an accepted step lowers the cost by less
    # than cost_rtol (or moves every unknown by less than 1e-8).
    counts = {"residual": 0, "jacobian": 0}

    def objective(u, with_jac):
        counts["jacobian" if with_jac else "residual"] += 1
        return (*evaluate(u, with_jac), None)

    def on_step(st):
        print(f"  coexos-id iter {st.iterations:3d}  cost {st.history[-1]:.6g}  lambda {st.lam:.2g}  "
              f"t {time.perf_counter() - t_compiled:.1f} s", flush=True)

    r, J, _ = objective(u0, True)
    st = optimize.levenberg_marquardt(objective, u0.copy(), r, J, None,
                                      optimize.LMOptions(max_iter, lambda0=1e-3, tolerance=cost_rtol, tries=12),
                                      on_step=on_step)
    u, r, J, iters, cost = st.u, st.r, st.J, st.iterations, st.history[-1]
    status = {"iterations": "max_iter", "no improvement": "no_improvement", "tolerance": "cost_tol",
              "step": "x_tol"}[st.stop]
    n_res, n_jac = 1 + counts["residual"], counts["jacobian"]
    t_opt = time.perf_counter()
    cov, _ = uncertainty.covariance(J, r, n)
    ci_lo, ci_hi = uncertainty.confidence_intervals(u, cov, lo, hi)
    t_end = time.perf_counter()
    return {"x": np.asarray(residuals.to_physical(u, lo, hi)), "ci_lo": np.asarray(ci_lo), "ci_hi": np.asarray(ci_hi),
            "wall_s": t_end - t_start, "setup_compile_s": t_compiled - t_start, "optimize_s": t_opt - t_compiled,
            "iterations": iters, "residual_evals": n_res, "jacobian_evals": n_jac, "cost": cost,
            "termination": status, "jacobian_mode": mode}


# ---------------------------------------------------------------------------
# Report

def summarize(res: dict, specs) -> dict:
    truth = np.array([p.truth for p in specs])
    rel = np.abs(res["x"] - truth) / np.abs(truth)
    covered = (res["ci_lo"] <= truth) & (truth <= res["ci_hi"])
    res = dict(res)
    res.update(rel_error=rel, max_rel_error=float(rel.max()), ci_covers_truth=covered)
    return res


def to_jsonable(obj):
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def print_report(info, cfg, specs, sy, co) -> None:
    print("\n== machine")
    for k, v in info.items():
        print(f"  {k:16s} {v}")
    print(f"\n== problem: {cfg['participants']} participant(s) x {cfg['horizon_s']} s at "
          f"{cfg['dt_s'] * 1e3:g} ms ({cfg['steps_per_trial']} steps/trial), noise {cfg['noise_m'] * 1e3:g} mm, "
          f"{len(specs)} parameters, {cfg['residuals']} residuals")
    hdr = f"{'parameter':28s} {'truth':>9s} {'initial':>9s} | {'sysid':>9s} {'err':>7s} {'95% CI':>21s} | " \
          f"{'coexos':>9s} {'err':>7s} {'95% CI':>21s}"
    print(hdr)
    print("-" * len(hdr))
    for i, p in enumerate(specs):
        ci_s = f"[{sy['ci_lo'][i]:.4g}, {sy['ci_hi'][i]:.4g}]"
        ci_c = f"[{co['ci_lo'][i]:.4g}, {co['ci_hi'][i]:.4g}]"
        print(f"{p.name:28s} {p.truth:9.4g} {p.initial:9.4g} | {sy['x'][i]:9.4g} {100 * sy['rel_error'][i]:6.2f}% "
              f"{ci_s:>21s} | {co['x'][i]:9.4g} {100 * co['rel_error'][i]:6.2f}% {ci_c:>21s}")
    print("\n== side by side")
    rows = [("wall time [s]", sy["wall_s"], co["wall_s"]),
            ("  of which setup/compile [s]", sy["setup_s"], co["setup_compile_s"]),
            ("  of which optimisation [s]", sy["optimize_s"], co["optimize_s"]),
            ("iterations", sy["iterations"], co["iterations"]),
            ("final cost 0.5|r|^2", sy["cost"], co["cost"]),
            ("max relative error", sy["max_rel_error"], co["max_rel_error"]),
            ("CIs covering truth", int(np.sum(sy["ci_covers_truth"])), int(np.sum(co["ci_covers_truth"])))]
    print(f"{'':32s} {'mujoco.sysid':>14s} {'coexos-id':>14s}")
    for name, a, b in rows:
        print(f"{name:32s} {a:14.6g} {b:14.6g}")
    print(f"sysid: {sy['termination']} [{sy['residual']}, {sy['n_threads']} threads]")
    print(f"coexos-id: {co['termination']} [jacobian {co['jacobian_mode']}, "
          f"{co['residual_evals']} residual + {co['jacobian_evals']} Jacobian evaluations]")
    print(f"\nwall-time ratio sysid / coexos-id: {sy['wall_s'] / co['wall_s']:.3f} "
          f"(optimisation only, compile excluded: {sy['optimize_s'] / co['optimize_s']:.3f}); "
          f">1 means coexos-id is faster")
    print(f"max-error ratio coexos-id / sysid: {co['max_rel_error'] / max(sy['max_rel_error'], 1e-300):.3f}")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--participants", type=int, default=1, help="independent trials sharing the sliders (default 1)")
    ap.add_argument("--horizon-s", type=float, default=1.5,
                    help="seconds per trial (default 1.5: settle and the ramp to 45 deg; full cycle ~6.1 s at 45 deg/s)")
    ap.add_argument("--speed-deg-s", type=float, default=45.0, help="mean elevation speed [deg/s] (default 45)")
    ap.add_argument("--noise-m", type=float, default=2e-4, help="sensor noise std [m] (default 0.2 mm)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=50, help="iteration cap for both solvers")
    ap.add_argument("--cost-rtol", type=float, default=1e-6,
                    help="coexos-id stops when an accepted step lowers the cost by less than this fraction "
                         "(default 1e-6: at the noise floor one standard deviation of a parameter is worth "
                         "about 1/n_residuals of the cost)")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="mujoco.sysid rollout threads (all cores)")
    ap.add_argument("--sysid-residual", choices=("batched", "per-trial"), default="batched",
                    help="batched: all trials in one mujoco.rollout call; per-trial: build_residual_fn")
    ap.add_argument("--jacobian", choices=("auto", "vmap", "vmap-trials", "loop", "fd", "fd-batch"), default="auto",
                    help="coexos-id Jacobians: vmap = vmap over trials and jacfwd columns (GPU); "
                         "vmap-trials = vmap over trials, one JVP per column; loop = per trial and column "
                         "(CPU); fd = central differences from the compiled residual (no JVP); "
                         "auto: as coexos-id fit (fd on a CPU, vmap otherwise)")
    prec = ap.add_mutually_exclusive_group()
    prec.add_argument("--x64", dest="x64", action="store_true", default=None, help="float64 MJX (CPU default)")
    prec.add_argument("--no-x64", dest="x64", action="store_false", help="float32 MJX (accelerator default)")
    ap.add_argument("--skip-sysid", action="store_true", help="run coexos-id only")
    ap.add_argument("--json", type=Path, help="write the results here (atomically)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.json is not None and args.json.exists() and not args.overwrite:
        print(f"error: {args.json} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    if args.participants < 1 or args.horizon_s <= 0 or args.noise_m < 0 or args.threads < 1:
        print("error: need --participants >= 1, --horizon-s > 0, --noise-m >= 0, --threads >= 1", file=sys.stderr)
        return 2
    import jax

    from coexos_id import jaxsetup
    x64 = args.x64 if args.x64 is not None else jax.default_backend() == "cpu"
    jaxsetup.configure(x64=x64)

    specs = PB.parameter_specs()
    truth_model = PB.bare_spec().compile()
    trials = PB.make_trials(truth_model, args.participants, args.horizon_s, args.speed_deg_s, args.noise_m,
                            args.seed, nthread=args.threads)
    info = machine_info()
    cfg = {"participants": args.participants, "horizon_s": args.horizon_s, "speed_deg_s": args.speed_deg_s,
           "dt_s": truth_model.opt.timestep, "steps_per_trial": int(trials[0].ctrl.shape[0] - 1),
           "noise_m": args.noise_m, "seed": args.seed, "max_iter": args.max_iter, "cost_rtol": args.cost_rtol,
           "residuals": int(sum(t.sensor.size for t in trials)),
           "trials": [{"name": t.name, "elbow_deg": t.elbow_deg, "speed_deg_s": t.speed_deg_s} for t in trials],
           "parameters": [{"name": p.name, "truth": p.truth, "initial": p.initial, "lo": p.lo, "hi": p.hi}
                          for p in specs]}
    print(f"simulated {len(trials)} trial(s) with C MuJoCo; fitting {len(specs)} parameters", flush=True)

    if args.skip_sysid:
        nan = np.full(len(specs), np.nan)
        sy = {"x": nan, "ci_lo": nan, "ci_hi": nan, "wall_s": np.nan, "setup_s": np.nan, "optimize_s": np.nan,
              "iterations": 0, "cost": np.nan, "termination": "skipped", "n_threads": 0, "residual": "-"}
    else:
        print("mujoco.sysid ...", flush=True)
        sy = run_sysid(trials, specs, args.threads, args.max_iter, args.sysid_residual == "batched")
    print(f"  {sy['wall_s']:.2f} s; coexos-id ({'float64' if x64 else 'float32'}, {jax.default_backend()}) ...",
          flush=True)
    co = run_coexos(trials, specs, args.max_iter, args.jacobian, args.cost_rtol)
    sy, co = summarize(sy, specs), summarize(co, specs)
    info["loadavg_after_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    print_report(info, cfg, specs, sy, co)
    if args.json is not None:
        out = {"format": "coexos-id/bench-fit-vs-mujoco-sysid", "version": 1, "machine": info, "problem": cfg,
               "mujoco_sysid": sy, "coexos_id": co,
               "ratios": {"wall_time_sysid_over_coexos": sy["wall_s"] / co["wall_s"],
                          "optimize_time_sysid_over_coexos": sy["optimize_s"] / co["optimize_s"],
                          "max_error_coexos_over_sysid": co["max_rel_error"] / max(sy["max_rel_error"], 1e-300)}}
        from coexos_id import fileio
        fileio.write_json_atomic(args.json, to_jsonable(out))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
