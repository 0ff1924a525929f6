"""A measured trial prepared for the simulation: the drives' reference and feed-forward, the weighted targets.

:func:`prepare` turns one trial's channels into a :class:`~coexos_id.identify.residuals.TrialData`: the
measured angles smoothed into the drives' reference, the feed-forward of their tracking error
(``residuals.drive_feedforward_basis``) rebuilt from the measured torque -- tared, low-passed, and with its
rate, so that the fitted torque delay advances it -- and the measured channels as targets.
:func:`pad_batch` pads the trials of a fit to one length, weights them by the noise levels and stacks them.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import butter, savgol_filter, sosfiltfilt

from coexos_id.data import trialio
from coexos_id.identify import residuals
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.model import params
from coexos_id.physics.forces import Condition, SimConfig
from coexos_id.physics.sim import Simulator


@dataclasses.dataclass(frozen=True)
class RawTrial:
    """A trial as loaded from a dataset: columns (SI) and what the manifest says about it."""
    trial_id: str
    participant: str
    columns: dict
    lock: np.ndarray       # (6,)
    strapped: np.ndarray   # (2,)
    experiment: str = ""
    base: params.Params | None = None            # the participant's fixed parameters (None: the fit's base)
    delays_s: tuple[float, float] = (0.0, 0.0)   # importer's estimates (draw-wire, torque): start values

    def fixed_params(self, base: params.Params) -> params.Params:
        """The parameters the fit holds for this trial: ``base``'s device, the participant's own set-up."""
        return base if self.base is None else params.Params(base.device, self.base.participant)


def prepare(raw: RawTrial, sim: Simulator, max_trial_s: float, base: params.Params,
            feedforward: SimConfig | None = None, start_transient_s: float = 0.0,
            torque_tare_nm: np.ndarray | None = None, torque_lowpass_hz: float = 0.0,
            torque_delay: bool = True, logged_reference: bool = False,
            end_stop_window_s: float = 0.0) -> tuple[residuals.TrialData, int]:
    """Measured channels -> reference for the drives and weighted targets (NumPy, unpadded).

    ``feedforward``: the fit's simulation settings; with it the drives' reference
    carries the tracking-error feed-forward of ``residuals.drive_feedforward_basis`` so
    that the simulated joints follow the measured angles instead of lagging them.
    ``torque_tare_nm`` (5,): the torque sensors' offsets, taken out of the torque that the
    feed-forward reads (a sensor's offset is not a torque the drive applied; fit/README.md, "Sensor errors").
    ``torque_lowpass_hz`` > 0: that torque through a zero-phase low-pass first (its noise is no torque the
    drive applied either; fit/README.md, "Feed-forward torque"); ``torque_delay``: the basis carries the
    torque's rate, so that the fitted torque delay advances the torque the feed-forward reads.
    ``logged_reference``: the drives follow the reference the device logged (``ref_R*_rad``, a cubic spline
    through its samples) with their own PD loop and gear friction, as the device ran them; nothing is
    rebuilt from the measured angles or torques (``feedforward`` is then ignored).
    Samples before ``start_transient_s`` get zero weight, and with ``end_stop_window_s`` > 0 the samples
    within that time of each end-stop arrival of the measured draw wires (:func:`end_stop_arrivals`).
    Returns ``(trial, simulation steps)``.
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
    d = np.stack([c[k] for k in residuals.CHANNELS_D], axis=1)
    tq = np.stack([c[k] for k in residuals.CHANNELS_T], axis=1)
    fixed = raw.fixed_params(base)
    ff_e = ff_ed = None
    if logged_reference:
        q, qd = _logged_reference(raw, t, t_sim)
        feedforward = None
    else:
        q = np.stack([np.interp(t_sim, t, angles[:, j]) for j in range(5)], axis=1)
        # The encoders are quantised: smooth before differentiating (window ~50 ms, cubic).
        win = max(5, int(round(0.05 / sim.dt)) | 1)
        q_raw = q
        q = savgol_filter(q_raw, win, 3, axis=0, mode="interp")
        qd = np.gradient(q, sim.dt, axis=0)
    if feedforward is not None:
        fixed = without_drive_friction(fixed)
        qdd = savgol_filter(q_raw, win, 3, deriv=2, delta=sim.dt, axis=0, mode="interp")
        tq_drive = tq if torque_tare_nm is None else tq - np.asarray(torque_tare_nm, float)[None, :]
        tq_sim = np.stack([np.interp(t_sim, t, tq_drive[:, j]) for j in range(5)], axis=1)
        if torque_lowpass_hz > 0:
            tq_sim = lowpass(tq_sim, torque_lowpass_hz, sim.dt)
        # The rate of the torque the feed-forward reads: T(t + tau) ~ T(t) + tau T'(t).  Without the low-pass it
        # is mostly the noise's, and the fitted delays stay short (fit/README.md, "Feed-forward torque").
        rate = np.gradient(tq_sim, sim.dt, axis=0) if torque_delay else None
        ff_e, ff_ed = residuals.drive_feedforward_basis(q, qd, qdd, tq_sim,
                                                        np.asarray(fixed.device.drives.armature_kg_m2),
                                                        feedforward, sim.dt, rate)
    weight = (t >= start_transient_s).astype(float)[:, None]
    if end_stop_window_s > 0:
        lo, hi = (np.asarray(lim[:d.shape[1]], float) for lim in (sim.layout.passive_lo, sim.layout.passive_hi))
        for k in end_stop_arrivals(d, lo, hi):
            weight[np.abs(t - t[k]) <= end_stop_window_s + 1e-9] = 0.0
    return residuals.TrialData(Condition(np.asarray(raw.lock, float), np.asarray(raw.strapped, float)), q, qd, t,
                               d, tq, np.ones_like(d) * weight, np.ones_like(tq) * weight,
                               jax.tree.map(np.asarray, fixed), ff_e, ff_ed,
                               t_end=np.float64((n_sim // sim.substeps - 1) * sim.log_dt)), n_sim


def end_stop_arrivals(d: np.ndarray, lo: np.ndarray, hi: np.ndarray, margin_m: float = 1.5e-3,
                      approach_m: float = 1e-3) -> list[int]:
    """Samples at which a measured draw wire (``d`` (M, 3) [m], the sliders' travel limits ``lo``, ``hi``)
    comes within ``margin_m`` of an end stop, having been farther than ``margin_m + approach_m`` from every
    stop three samples before: an impact, not the noise of a slider that rests at or near its stop (P3 rests
    at its lower stop at the strapping pose).  A non-finite reading is never near a stop."""
    d = np.asarray(d, float)
    with np.errstate(invalid="ignore"):
        gap = np.minimum(hi - d, d - lo)
        near, far = gap < margin_m, gap > margin_m + approach_m
    arrive = np.zeros_like(near)
    arrive[3:] = near[3:] & ~near[2:-1] & far[:-3]
    return sorted({int(k) for k in np.flatnonzero(arrive.any(axis=1))})


def _logged_reference(raw: RawTrial, t: np.ndarray, t_sim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The drives' logged reference ``ref_R*_rad`` on the simulation grid, and its rate: a cubic spline
    through the samples (the device's references are smooth: minimum-jerk moves and holds)."""
    cols = trialio.REFERENCES
    missing = [k for k in cols if k not in raw.columns]
    if missing:
        raise FitError(f"trial {raw.trial_id}: drive_reference = \"logged\" needs the drives' logged reference, "
                       f"and the trial has no {', '.join(missing)}; fit such trials with drive_reference = "
                       f"\"measured\" (the drives rebuilt from the measured angles and torques)")
    ref = np.stack([np.asarray(raw.columns[k], float) for k in cols], axis=1)
    if not np.isfinite(ref).all():
        row = int(np.flatnonzero(~np.isfinite(ref).all(axis=1))[0])
        raise FitError(f"trial {raw.trial_id}: the logged reference is not finite at row {row}; "
                       f"fill or cut the trial, or fit with drive_reference = \"measured\"")
    spline = CubicSpline(t, ref, axis=0)
    return spline(t_sim), spline(t_sim, 1)


def lowpass(x: np.ndarray, cutoff_hz: float, dt: float) -> np.ndarray:
    """Zero-phase low-pass of samples ``x`` (T, k) at step ``dt``: a 2nd-order Butterworth run forwards and
    backwards (4th order, no delay; the cutoff is capped below the Nyquist frequency)."""
    sos = butter(2, min(cutoff_hz * 2.0 * dt, 0.99), output="sos")
    return sosfiltfilt(sos, x, axis=0) if x.shape[0] > 15 else x


def without_drive_friction(p: params.Params) -> params.Params:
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


def pad_batch(trials: list[residuals.TrialData], n_sims: list[int], cfg: FitConfig) -> residuals.TrialData:
    """Pad every trial to the longest one (padding carries zero weight), weight by the noise levels, stack."""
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
        if tr.ff_e is not None:     # past the end (never read: TrialData.t_end) the reference holds still, and so
            k = tr.ff_e.shape[0]    # does its tracking error, which holds the arm's load
            ff = {"ff_e": np.concatenate([tr.ff_e, np.repeat(tr.ff_e[:, -1:], ps, 1)], 1),
                  "ff_ed": np.concatenate([tr.ff_ed, np.zeros((k, ps, 5))], 1)}
        out.append(residuals.TrialData(tr.cond, q, qd, t_meas, pad(tr.d_meas), pad(tr.t2_meas),
                                       pad(tr.d_weight) / cfg.displacement_noise_m,
                                       pad(tr.t_weight) / cfg.torque_noise_nm, tr.base, **ff,
                                       sensor_model=sensor_model(cfg), t_end=tr.t_end))
    return jax.tree.map(lambda *x: np.stack(x), *out)


def sensor_model(cfg: FitConfig) -> np.ndarray:
    """``TrialData.sensor_model`` of a recipe: which sensor errors the residuals profile out."""
    sd = cfg.draw_wire_gain_sd
    return np.array([1.0 if cfg.torque_offsets else 0.0, 1.0 / sd ** 2 if sd > 0 else 0.0])
