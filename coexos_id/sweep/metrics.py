"""Figures of merit of one simulated trial, as pure array functions: JAX (traced, vmapped over samples and
experiments, the ``mjx`` backend) or NumPy (one trial at a time, the ``native`` backend), chosen by the
type of the inputs (:func:`array_module`), so both backends compute the same formulas.

Every metric is computed over a *window*: the logged samples whose protocol
phase is in the sweep's ``window_phases`` (default 3-5, the 45-120-45 deg
cycle) and that lie inside the experiment's horizon (``valid``).  Names carry
their units; the sweep table prefixes them with the experiment label
(``I.d3_max_m``).

=============================  ===========================================================
``d1_max_m`` .. ``d4_max_m``   largest slider displacement (signed, as ``experiments.summarize``)
``d3_loop_area_m_rad``         area of the d3-vs-elevation loop, shoelace over the window,
                               closed; positive when the descent lies above the ascent
                               (P3 lags on the way down, as the paper observes)
``torque_<J>_peak_nm``         peak |torque sensor| of R1-R5
``torque_<J>_rms_nm``          RMS torque of R1-R5
``force_<cuff>_peak_n``        peak magnitude of the tissue (interaction) force at each cuff
``range_excess_<J>_<m|rad>``   largest excursion of each passive joint beyond its range
``range_violation_time_s``     time with any passive joint beyond its range
``diverged``                   the state became non-finite (every other metric is then NaN)
=============================  ===========================================================
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from coexos_id.model import names


@dataclasses.dataclass(frozen=True)
class MetricLayout:
    """Static addresses and ranges the metrics need (hashable: part of the compiled program's key)."""
    slider_qpos: tuple[int, ...]
    active_qpos: tuple[int, ...]
    passive_qpos: tuple[int, ...]
    passive_lo: tuple[float, ...]
    passive_hi: tuple[float, ...]
    log_dt: float
    groups: tuple[str, ...]

    @staticmethod
    def of(sim, groups) -> "MetricLayout":
        return MetricLayout(tuple(sim.idx.slider_qpos), tuple(sim.idx.active_qpos), tuple(sim.idx.passive_qpos),
                            tuple(sim.layout.passive_lo), tuple(sim.layout.passive_hi), float(sim.log_dt),
                            tuple(groups))


def _range_unit(joint: str) -> str:
    return "m" if joint in names.SLIDERS else "rad"


def metric_names(groups) -> list[str]:
    """Metric names in output order for the chosen groups (``sweep.schema.METRIC_GROUPS``)."""
    out = []
    if "d_max" in groups:
        out += [f"d{k}_max_m" for k in range(1, 5)]
    if "loop_area" in groups:
        out += ["d3_loop_area_m_rad"]
    if "torque" in groups:
        out += [f"torque_{j}_peak_nm" for j in names.ACTIVE_JOINTS]
        out += [f"torque_{j}_rms_nm" for j in names.ACTIVE_JOINTS]
    if "cuff_force" in groups:
        out += [f"force_{c}_peak_n" for c in names.CUFFS]
    if "range" in groups:
        out += [f"range_excess_{j}_{_range_unit(j)}" for j in names.PASSIVE_JOINTS]
        out += ["range_violation_time_s"]
    return out + ["diverged"]


# ---------------------------------------------------------------------------
# Masked reductions (axis 0 = time)

def array_module(*arrays):
    """``numpy`` when every input is a NumPy array or scalar, else ``jax.numpy`` (traced or JAX arrays)."""
    return np if all(isinstance(a, (np.ndarray, np.generic)) for a in arrays) else jnp


def masked_max(x, mask):
    """Max over the samples where ``mask``. (T, ...) , (T,) -> (...)"""
    xp = array_module(x, mask)
    m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
    return xp.max(xp.where(m, x, -xp.inf), axis=0)


def masked_rms(x, mask):
    """Root mean square over the samples where ``mask``. (T, ...), (T,) -> (...)"""
    xp = array_module(x, mask)
    m = mask.reshape(mask.shape + (1,) * (x.ndim - 1)).astype(x.dtype)
    return xp.sqrt(xp.sum(m * x * x, axis=0) / xp.maximum(xp.sum(m, axis=0), 1.0))


def loop_area(x, y, mask):
    """Signed area enclosed by the polyline ``(x, y)`` over a contiguous ``mask``, closed end to start.

    Shoelace formula on coordinates relative to the first point (better
    conditioned); positive for a counter-clockwise loop in the (x right,
    y up) plane.  (T,), (T,), (T,) -> ()
    """
    xp = array_module(x, y, mask)
    first = xp.argmax(mask)
    last = mask.shape[0] - 1 - xp.argmax(mask[::-1])
    xr, yr = x - x[first], y - y[first]
    seg = mask[:-1] & mask[1:]
    cross = xr[:-1] * yr[1:] - xr[1:] * yr[:-1]
    closing = xr[last] * yr[first] - xr[first] * yr[last]      # zero after centring; kept for clarity
    return 0.5 * (xp.sum(xp.where(seg, cross, 0.0)) + closing)


def range_excess(q, lo, hi):
    """Distance beyond ``[lo, hi]`` (0 inside). (T, n), (n,), (n,) -> (T, n)"""
    xp = array_module(q, lo, hi)
    return xp.maximum(xp.maximum(lo - q, q - hi), 0.0)


# ---------------------------------------------------------------------------

def trial_metrics(traj, phase, valid, window_phases, lay: MetricLayout) -> jax.Array:
    """All metrics of one trial as one vector, in ``metric_names(lay.groups)`` order.

    ``traj``: a ``sim.Trajectory`` (T log samples); ``phase`` (T,) int; ``valid``
    (T,) bool (False on padding beyond the horizon); ``window_phases`` (K,) int.  All NumPy: computed
    in NumPy (the ``native`` backend); else in JAX.
    """
    qpos = traj.qpos
    xp = array_module(qpos, traj.torque_sensor_nm, traj.tissue_force_n, phase, valid, window_phases)
    dtype = qpos.dtype
    win = valid & xp.isin(phase, window_phases)
    finite = xp.all(xp.where(valid[:, None], xp.isfinite(qpos), True))
    out = []
    d = qpos[:, xp.array(lay.slider_qpos)]
    if "d_max" in lay.groups:
        out.append(masked_max(d, win))
    if "loop_area" in lay.groups:
        phi = qpos[:, lay.active_qpos[1]]
        out.append(loop_area(phi, d[:, 2], win)[None])
    if "torque" in lay.groups:
        tau = traj.torque_sensor_nm
        out += [masked_max(xp.abs(tau), win), masked_rms(tau, win)]
    if "cuff_force" in lay.groups:
        f = xp.sqrt(xp.sum(traj.tissue_force_n ** 2, axis=-1))          # (T, 2)
        out.append(masked_max(f, win))
    if "range" in lay.groups:
        q = qpos[:, xp.array(lay.passive_qpos)]
        exc = range_excess(q, xp.asarray(lay.passive_lo, dtype), xp.asarray(lay.passive_hi, dtype))
        out.append(masked_max(exc, win))
        out.append((xp.sum(win & xp.any(exc > 0.0, axis=1)) * lay.log_dt)[None].astype(dtype))
    vec = xp.concatenate([xp.atleast_1d(o).astype(dtype) for o in out])
    vec = xp.where(finite, vec, xp.nan)
    return xp.concatenate([vec, (~finite).astype(dtype)[None]])


def trajectory_record(traj, lay: MetricLayout, every: int) -> dict[str, jax.Array]:
    """The stored part of a trajectory, every ``every``-th log sample."""
    sl = slice(None, None, every)
    xp = array_module(traj.qpos)
    return {"d_m": traj.qpos[sl][:, xp.array(lay.slider_qpos)],
            "angle_rad": traj.qpos[sl][:, xp.array(lay.active_qpos)],
            "torque_nm": traj.torque_sensor_nm[sl],
            "tissue_force_n": traj.tissue_force_n[sl]}


TRAJECTORY_FIELDS = {"d_m": ("time", "slider"), "angle_rad": ("time", "joint"), "torque_nm": ("time", "joint"),
                     "tissue_force_n": ("time", "cuff", "axis")}
TRAJECTORY_WIDTH = 4 + 5 + 5 + 6      # scalars per stored log sample
