"""What both tables share: machine info, the mujoco.sysid import, summaries of a fit, JSON conversion."""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path

import numpy as np


def machine_info(with_jax: bool = True) -> dict:
    """CPU model, cores, load average, versions (and JAX's device when ``with_jax``)."""
    import mujoco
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
    out = {"cpu_model": cpu, "cpu_count": os.cpu_count(), "cpu_usable": usable,
           "loadavg_1_5_15": [round(x, 2) for x in os.getloadavg()],
           "python": platform.python_version(), "mujoco": mujoco.__version__}
    if with_jax:
        import jax
        dev = jax.devices()[0]
        out.update(jax_backend=jax.default_backend(), device_kind=getattr(dev, "device_kind", str(dev)),
                   jax=jax.__version__, x64=str(jax.numpy.asarray(1.0).dtype) == "float64")
    return out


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


def sysid_optimize(pd, residual_fn, max_iter: int):
    """mujoco.sysid's ``optimize(optimizer="mujoco")`` and its 95 % intervals -> dict (times, x, CIs, cost)."""
    import io
    import time
    _, optimize, _, _, _, _ = import_sysid()
    t0 = time.perf_counter()
    log = io.StringIO()
    opt_params, result = optimize.optimize(pd, residual_fn, optimizer="mujoco", verbose=False,
                                           max_iters=max_iter, output=log)
    x = opt_params.as_vector()
    t_opt = time.perf_counter()
    r_star = residual_fn(x, opt_params)[0]
    _, half = optimize.calculate_intervals(r_star, result.jac)
    t_end = time.perf_counter()
    r = np.concatenate(r_star)
    lines = log.getvalue().splitlines()
    term = [ln for ln in lines if ln.startswith("Terminated")]
    return {"x": x, "ci_lo": x - half, "ci_hi": x + half, "optimize_s": t_opt - t0, "intervals_s": t_end - t_opt,
            "iterations": len([ln for ln in lines if ln.startswith("iter")]), "cost": float(0.5 * r @ r),
            "termination": term[0] if term else ""}


def summarize(res: dict, truth) -> dict:
    """``res`` plus the relative error of each estimate, the largest, and which intervals cover the truth."""
    truth = np.asarray(truth, float)
    rel = np.abs(np.asarray(res["x"]) - truth) / np.abs(truth)
    covered = (np.asarray(res["ci_lo"]) <= truth) & (truth <= np.asarray(res["ci_hi"]))
    res = dict(res)
    res.update(rel_error=rel, max_rel_error=float(np.max(rel)), ci_covers_truth=covered)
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


def skipped(n: int) -> dict:
    """A placeholder result for a side that was not run."""
    nan = np.full(n, np.nan)
    return {"x": nan, "ci_lo": nan, "ci_hi": nan, "wall_s": np.nan, "setup_s": np.nan, "optimize_s": np.nan,
            "iterations": 0, "cost": np.nan, "termination": "skipped"}
