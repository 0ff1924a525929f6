"""Time alignment of sensor streams: estimate the delay of one stream relative to the encoders.

The trial's clock is the encoder stream's (the drives' controller).  Torque
sensors and draw-wire sensors reach the log through other paths (amplifiers,
a separate DAQ), each with its own delay; DESIGN.md §5: a one-sample offset
biased every identified parameter by about 1 %.  So importers estimate the
delay of every stream and report it.  Two estimators:

``estimate_delay_pair`` (method ``sync-pair``) -- the reliable one.  The same
quantity recorded on both clocks (a *sync* channel: e.g. the lab DAQ also
samples a copy of the R2 encoder, or a trigger line both systems see) is a
plain cross-correlation problem: for each candidate delay ``tau`` the
reference copy is shifted, ``r(t - tau)``, and the stream's copy regressed on
``[1, r(t - tau)]`` (gain and offset free, so units need not match); ``tau``
minimises the residual, refined by a parabola through the three best points of
a grid of a tenth of a sample.  On smooth motion it finds the delay to a small
fraction of a sample (tests: < 0.3 ms at 100 Hz with sensor noise).

``estimate_delay_motion`` (method ``motion-model``) -- an indicator only.
Without a sync channel the stream's channels (torque, displacement) are
nonlinear, direction-dependent functions of the motion.  The same lagged
regression is run on features of the shifted motion angle ``u`` (the encoder
channel that moves most, normally R2)::

    1, u, u^2, u^3,  b, b*u, b*u^2,  du/dt, d2u/dt2

(``b``: direction of the last movement, +1 up, -1 down, 0 before any).  Tissue
hysteresis, friction and the drives' dynamics look like a lag to this model:
on simulated trials of the paper's protocol with *no* delay it reported 3-26 ms
for torques and up to the search limit for draw-wires (datasets/README.md,
"Time alignment").  So its result is reported with ``reliable = False`` and is
never applied; the fit has to treat such a stream's delay as a nuisance
parameter (simulate, shift, compare).
"""

from __future__ import annotations

import dataclasses

import numpy as np

PAIR = "sync-pair"
MOTION = "motion-model"


@dataclasses.dataclass(frozen=True)
class DelayEstimate:
    delay_s: float            # the stream's sample stamped t holds the value of t - delay_s
    r2: float                 # share of the target variance explained at the optimum
    sharpness: float          # relative rise of the residual one sample period away from the optimum
    reliable: bool            # apply it only if True
    method: str

    def as_json(self) -> dict:
        return dataclasses.asdict(self)


def direction_memory(u: np.ndarray, t_s: np.ndarray, frac: float = 0.1) -> np.ndarray:
    """+1/-1: the direction of the last movement faster than ``frac`` of the peak speed; 0 before any."""
    du = np.gradient(u, t_s)
    thr = frac * np.max(np.abs(du)) if du.size else 0.0
    moving = np.abs(du) > thr
    sign = np.where(moving, np.sign(du), 0.0)
    idx = np.where(moving, np.arange(u.size), -1)
    last = np.maximum.accumulate(idx)
    return np.where(last >= 0, sign[np.maximum(last, 0)], 0.0)


def motion_features(u: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """(T, 9) regressors of a target channel on the motion angle ``u`` (see the module docstring)."""
    span = np.ptp(u)
    z = (u - u.mean()) / (span if span > 0 else 1.0)
    b = direction_memory(u, t_s)
    du = np.gradient(u, t_s)
    ddu = np.gradient(du, t_s)
    sd = lambda x: x / (np.std(x) if np.std(x) > 0 else 1.0)
    return np.stack([np.ones_like(z), z, z**2, z**3, b, b * z, b * z**2, sd(du), sd(ddu)], axis=1)


def motion_channel(angles_rad: np.ndarray) -> int:
    """Index of the encoder channel that moves most (the protocol's elevation, R2)."""
    return int(np.argmax(np.ptp(angles_rad, axis=0)))


def _lagged_fit(t_s, u, y, tau, keep, features):
    us = np.interp(t_s - tau, t_s, u)
    f = features(us, t_s)[keep]
    coef, *_ = np.linalg.lstsq(f, y[keep], rcond=None)
    r = y[keep] - f @ coef
    return float(np.sum(r**2))


def _pair_features(r: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    return np.stack([np.ones_like(r), r], axis=1)


def _lagged_regression(t_s, u, targets, features, method: str, max_delay_s: float,
                       resolution_s: float | None, min_r2: float) -> DelayEstimate:
    t_s = np.asarray(t_s, dtype=float)
    u = np.asarray(u, dtype=float)
    y = np.asarray(targets, dtype=float)
    y = y[:, None] if y.ndim == 1 else y
    if t_s.size < 20 or not (np.isfinite(t_s).all() and np.isfinite(u).all() and np.isfinite(y).all()) \
            or np.any(np.diff(t_s) <= 0):
        return DelayEstimate(0.0, 0.0, 0.0, False, method)
    period = float(np.median(np.diff(t_s)))
    std = y.std(axis=0)
    y = y[:, std > 0]
    if y.shape[1] == 0 or np.ptp(u) <= 0:
        return DelayEstimate(0.0, 0.0, 0.0, False, method)
    y = (y - y.mean(axis=0)) / y.std(axis=0)
    step = resolution_s or min(period / 10.0, 1e-3)
    taus = np.arange(-max_delay_s, max_delay_s + step / 2, step)
    keep = (t_s >= t_s[0] + max_delay_s + period) & (t_s <= t_s[-1] - max_delay_s - period)
    if keep.sum() < 20:
        return DelayEstimate(0.0, 0.0, 0.0, False, method)
    rss = np.array([_lagged_fit(t_s, u, y, tau, keep, features) for tau in taus])
    k = int(np.argmin(rss))
    tau = float(taus[k])
    if 0 < k < taus.size - 1:
        a, b, c = rss[k - 1], rss[k], rss[k + 1]
        den = a - 2 * b + c
        if den > 0:
            tau += 0.5 * step * (a - c) / den
    best = min(_lagged_fit(t_s, u, y, tau, keep, features), float(rss[k]))
    total = float(np.sum(y[keep] ** 2))
    r2 = 1.0 - best / total if total > 0 else 0.0
    near = min(_lagged_fit(t_s, u, y, tau - period, keep, features),
               _lagged_fit(t_s, u, y, tau + period, keep, features))
    rise = near / best - 1.0 if best > 0 else float("inf")
    at_edge = k in (0, taus.size - 1)
    reliable = bool(method == PAIR and r2 >= min_r2 and rise > 0.01 and not at_edge)
    return DelayEstimate(tau, float(r2), float(rise), reliable, method)


def estimate_delay_pair(t_s: np.ndarray, reference: np.ndarray, copy: np.ndarray, *, max_delay_s: float = 0.1,
                        resolution_s: float | None = None, min_r2: float = 0.99) -> DelayEstimate:
    """Delay [s] of a stream from its copy ``copy`` (T,) of the reference-clock signal ``reference`` (T,).

    Both share the time stamps ``t_s`` (T,).  ``reliable`` needs the copy to be
    explained to ``min_r2`` and the optimum to be sharp and inside the search range.
    """
    return _lagged_regression(t_s, reference, copy, _pair_features, PAIR, max_delay_s, resolution_s, min_r2)


def estimate_delay_motion(t_s: np.ndarray, motion_rad: np.ndarray, targets: np.ndarray, *,
                          max_delay_s: float = 0.05, resolution_s: float | None = None) -> DelayEstimate:
    """Indicative delay [s] of the stream ``targets`` (T, m) from the motion angle (T,); never reliable."""
    return _lagged_regression(t_s, motion_rad, targets, motion_features, MOTION, max_delay_s, resolution_s, 1.0)


def estimate_stream_delays(t_s: np.ndarray, angles_rad: np.ndarray, streams: dict[str, np.ndarray], *,
                           max_delay_s: float = 0.05) -> dict[str, DelayEstimate]:
    """Motion-model delay of each stream ``{name: (T, m) channels}`` relative to the encoders (indicative)."""
    angles_rad = np.asarray(angles_rad, dtype=float)
    u = angles_rad[:, motion_channel(angles_rad)]
    return {name: estimate_delay_motion(t_s, u, chans, max_delay_s=max_delay_s) for name, chans in streams.items()}


def shift_stream(t_s: np.ndarray, values: np.ndarray, delay_s: float) -> np.ndarray:
    """Undo a delay: values re-sampled at ``t + delay`` (linear; the ends hold their last value)."""
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        return np.interp(t_s + delay_s, t_s, values)
    return np.stack([np.interp(t_s + delay_s, t_s, values[:, k]) for k in range(values.shape[1])], axis=1)
