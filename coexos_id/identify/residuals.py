"""The fit's objective: per-trial residuals, bound transforms, Jacobians (exact or central differences).

Pure functions only; the optimisers are in ``optimize.py``, the intervals in ``uncertainty.py``,
the loop's driver (progress, checkpoints, files) in ``run.py``.

Problem layout
--------------
The unknowns are a vector ``u`` in unconstrained space (``params`` bounds
through a scaled sigmoid), laid out as ``[device | participant 1 | ... |
participant P]``: device parameters are shared by the cohort, tissue and
shoulder parameters (and the channel time offsets) belong to one participant.
Each trial sees ``[device | its participant | its own delays]``
(``FitLayout.trial_columns``), so its Jacobian has few columns, computed
exactly by forward-mode AD or by central differences; the cohort's normal
equations are assembled from those blocks.

Residuals of a trial: simulated minus measured d1-d3 [m] and T1-T5 [N*m],
each divided by its noise level, at the measured sample times shifted by the
trial's channel delays (``offset.draw_wire_s``, ``offset.torque_s``):
a channel that lags by ``tau`` shows at time ``t`` what happened at ``t - tau``.
The simulated readings carry the sensors' own errors -- an offset per torque sensor
and trial, a gain per draw-wire sensor and trial -- profiled out in closed form
(:func:`sensor_errors`, variable projection).
The drives follow the measured angles plus the feed-forward of their PD loop's
tracking error (:func:`drive_feedforward_basis`), so that the simulated joints do
not lag the measured ones.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import expit

from coexos_id.model import params, units
from coexos_id.physics.forces import Condition, SimConfig
from coexos_id.physics.sim import Simulator
from coexos_id.pytree import frozen_pytree

OFFSET_NAMES = ("offset.draw_wire_s", "offset.torque_s")
OFFSET_BOUND_S = 0.1       # |delay| <= 100 ms
CHANNELS_D = ("d1_m", "d2_m", "d3_m")
CHANNELS_T = tuple(f"torque_R{i}_nm" for i in range(1, 6))


@frozen_pytree
class TrialData:
    """One trial prepared for the simulation; arrays padded to the batch's common length."""
    cond: Condition
    q_ref: jax.Array          # (T_sim, 5) reference for the drives: measured angles, smoothed
    qd_ref: jax.Array         # (T_sim, 5)
    t_meas: jax.Array         # (M,) measured sample times [s] from the trial start
    d_meas: jax.Array         # (M, 3) d1-d3 [m]
    t2_meas: jax.Array        # (M, 5) torques [N*m]
    d_weight: jax.Array       # (M, 3) 1/sigma, 0 where absent or padded
    t_weight: jax.Array       # (M, 5)
    base: params.Params            # the trial's participant's fixed parameters (anthropometrics, set-up)
    ff_e: jax.Array | None = None    # (5, T_sim, 5) drive feed-forward basis (see ``drive_feedforward_basis``)
    ff_ed: jax.Array | None = None   # (5, T_sim, 5) its time derivative
    sensor_model: jax.Array | None = None
    # (2,) which sensor errors are profiled (``sensor_errors``): [torque offsets (1) or not (0), precision
    # 1/sd^2 of the draw-wire gains' prior around 1 (0: gains not fitted)]; None: neither
    t_end: jax.Array | None = None
    # () the time [s] of the trial's own last simulated log sample: the simulated readings are taken no later
    # (what the grid's end gives a trial alone); the rows after it pad the trial to the batch's longest.
    # None: the grid's end


@dataclasses.dataclass(frozen=True)
class FitLayout:
    """Which flat names are fitted and where they sit in ``u``: ``[device | participants | trials]``.

    Device parameters are shared by all trials; participant parameters by the
    trials of one participant; trial parameters (the channel delays: a DAQ that
    is not synchronised starts with a new delay at every recording) by one trial.
    """
    device_names: tuple[str, ...]
    participant_names: tuple[str, ...]
    participants: tuple[str, ...]
    trial_param_names: tuple[str, ...]
    trials: tuple[str, ...]
    trial_participants: tuple[str, ...]      # participant of each trial

    @property
    def n_device(self) -> int:
        return len(self.device_names)

    @property
    def n_participant(self) -> int:
        return len(self.participant_names)

    @property
    def size(self) -> int:
        return (self.n_device + self.n_participant * len(self.participants)
                + len(self.trial_param_names) * len(self.trials))

    def trial_columns(self, i: int) -> np.ndarray:
        """Entries of ``u`` that trial ``i`` sees, in the order of :meth:`trial_names`."""
        k = self.participants.index(self.trial_participants[i])
        p0 = self.n_device + k * self.n_participant
        t0 = self.n_device + self.n_participant * len(self.participants) + i * len(self.trial_param_names)
        return np.concatenate([np.arange(self.n_device), np.arange(p0, p0 + self.n_participant),
                               np.arange(t0, t0 + len(self.trial_param_names))]).astype(int)

    def labels(self) -> list[str]:
        """Global names of the entries of ``u``: device names, ``PID/name``, ``TRIAL/name``."""
        return (list(self.device_names) + [f"{pid}/{n}" for pid in self.participants for n in self.participant_names]
                + [f"{tid}/{n}" for tid in self.trials for n in self.trial_param_names])

    def trial_names(self) -> tuple[str, ...]:
        return self.device_names + self.participant_names + self.trial_param_names


def bounds(names) -> tuple[np.ndarray, np.ndarray]:
    """Physical bounds of fitted names (model parameters and offsets)."""
    lo, hi = [], []
    for n in names:
        if n in OFFSET_NAMES:
            lo.append(-OFFSET_BOUND_S)
            hi.append(OFFSET_BOUND_S)
        else:
            (spec,) = params.specs_of([n])
            lo.append(spec.lo)
            hi.append(spec.hi)
    return np.array(lo), np.array(hi)


def unit_of(name: str) -> str:
    """Unit of a fitted flat name, the channel delays included."""
    return "s" if name in OFFSET_NAMES else units.unit_of(name)


def to_physical(u, lo, hi, xp=jnp):
    sigmoid = jax.nn.sigmoid if xp is jnp else expit
    return lo + (hi - lo) * sigmoid(u)


def to_unconstrained(x, lo, hi):
    t = np.clip((np.asarray(x) - lo) / (hi - lo), 1e-12, 1 - 1e-12)
    return np.log(t) - np.log1p(-t)


def dphys_du(u, lo, hi):
    s = jax.nn.sigmoid(u)
    return (hi - lo) * s * (1 - s)


def reading_times(trial: TrialData, delay_s, xp=jnp):
    """The simulated times a stream's samples read: ``t_meas - delay``, no later than the trial's own last
    simulated sample (``TrialData.t_end``: never the padding of a shorter trial)."""
    t = trial.t_meas - delay_s
    return t if trial.t_end is None else xp.minimum(t, trial.t_end)


def _interp(t_query, t_grid, values, xp=jnp):
    """Linear interpolation of (T, k) values on a uniform grid at t_query (M,) -> (M, k)."""
    dt = t_grid[1] - t_grid[0]
    x = xp.clip((t_query - t_grid[0]) / dt, 0.0, t_grid.shape[0] - 1.000001)
    i = xp.floor(x).astype(xp.int32)
    w = (x - i)[:, None]
    return values[i] * (1 - w) + values[i + 1] * w


def drive_feedforward_basis(q, qd, qdd, torque_nm, armature_kg_m2, cfg: SimConfig, dt: float,
                            torque_rate_nm_s=None):
    """Tracking-error basis that makes the simulated drives follow the *measured* angles.

    The simulated drives are PD loops (``cfg.kp/kd``) on a reference.  Driven with
    the measured angles as the reference, the simulation lags them by the loop's
    tracking error ``e`` with ``kp e + kd e' = tau_pd`` (about 1 mrad on R2 for
    5 N*m): a deterministic model error that biased every identified parameter
    (fit/README.md, "Uncertainty").  The PD torque the real motion needed follows
    from the output torque, the drive model and the measured motion,
    ``tau_pd = T + viscous w + armature a + (coulomb + stribeck exp(-(w/w_s)^2)) tanh(w/w_eps)``,
    which is linear in the drive parameters: ``e = E0 + viscous E1 + coulomb E2 + stribeck E3 + tau E4``
    with ``E_k`` the loop's response (implicit Euler, ``e(0) = 0``) to the basis signals.

    ``E4`` is the response to the torque's rate ``torque_rate_nm_s``: a torque sensor that lags by
    ``tau`` (``offset.torque_s``) reads at ``t`` the torque of ``t - tau``, so the torque the drive
    applied at ``t`` is ``T(t + tau) ~ T(t) + tau T'(t)``.  Built from the lagging torque as it is, the
    simulated torque lags too and the fitted torque delays come out short (1.3 ms of 2.1 ms on the
    bundled cohort: fit/README.md, "Feed-forward torque").  Zero where ``torque_rate_nm_s`` is None.
    ``q, qd, qdd, torque_nm``: (T, 5) at the simulation step ``dt``; returns
    ``(E (5, T, 5), E' (5, T, 5))`` (NumPy).  :func:`drive_reference` combines them.
    """
    kp = np.asarray(cfg.kp_nm_per_rad, float)
    kd = np.asarray(cfg.kd_nm_s_per_rad, float)
    w_eps, w_s = float(cfg.drive_w_eps_rad_s), float(cfg.drive_w_stribeck_rad_s)
    th = np.tanh(qd / w_eps)
    rate = np.zeros_like(torque_nm) if torque_rate_nm_s is None else np.asarray(torque_rate_nm_s, float)
    x = np.stack([torque_nm + np.asarray(armature_kg_m2) * qdd, qd, th, np.exp(-((qd / w_s) ** 2)) * th, rate])
    a = (kd / dt) / (kp + kd / dt)
    b = 1.0 / (kp + kd / dt)
    e = np.zeros_like(x)
    prev = np.zeros(x.shape[::2])
    for k in range(x.shape[1]):           # (5, 5) per step: cheap next to one simulated step
        prev = a * prev + b * x[:, k]
        e[:, k] = prev
    ed = (x - kp * e) / kd                 # exact for the loop: kp e + kd e' = x
    return e, ed


def drive_reference(trial: TrialData, p: params.Params, torque_delay_s=0.0, xp=jnp):
    """Reference of the simulated drives: measured angles plus the feed-forward tracking error.

    ``torque_delay_s``: the trial's torque delay (``offset.torque_s``), the coefficient of the basis'
    torque-rate term.  Traceable with ``xp=jax.numpy``; ``xp=numpy`` for the native engine."""
    if trial.ff_e is None:
        return trial.q_ref, trial.qd_ref
    dr = p.device.drives
    one = xp.ones_like(dr.coulomb_nm)
    coef = xp.stack([one, dr.viscous_nm_s_per_rad, dr.coulomb_nm, dr.stribeck_nm, one * torque_delay_s])
    return (trial.q_ref + xp.einsum("kj,ktj->tj", coef, trial.ff_e),
            trial.qd_ref + xp.einsum("kj,ktj->tj", coef, trial.ff_ed))


@dataclasses.dataclass(frozen=True)
class TrialPrelude:
    """What every trial residual does around its rollout: unknowns -> parameters, trajectory -> residuals."""
    model_names: tuple[str, ...]
    model_pos: np.ndarray        # where the model parameters sit in a trial's unknowns
    off_pos: dict                # offset name -> position in a trial's unknowns
    lo: np.ndarray
    hi: np.ndarray
    slider_q: np.ndarray         # qpos of the sliders d1-d3

    def physical(self, u, trial: TrialData, xp=jnp):
        """Unconstrained unknowns of a trial -> (physical values, the trial's Params)."""
        x = to_physical(u, self.lo, self.hi, xp)
        return x, params.with_values(trial.base, self.model_names, x[self.model_pos], xp)

    def offsets(self, x):
        """(draw-wire delay, torque delay) [s] of a trial's physical values (0 where not fitted)."""
        return tuple(x[self.off_pos[n]] if n in self.off_pos else 0.0 for n in OFFSET_NAMES)

    def reference(self, x, p: params.Params, trial: TrialData, xp=jnp):
        """The drives' reference of a trial at its physical values ``x`` (:func:`drive_reference`)."""
        return drive_reference(trial, p, self.offsets(x)[1], xp)

    def measurement_residual(self, x, trial: TrialData, time_s, qpos, torque_nm, xp=jnp):
        """Simulated minus measured readings of d1-d3 and T1-T5 at the measured (delayed) times, weighted:
        (M*8,).  The simulated readings carry the sensor errors that fit best (:func:`sensor_errors`)."""
        tau_d, tau_t = self.offsets(x)
        d_sim = _interp(reading_times(trial, tau_d, xp), time_s, qpos[:, self.slider_q], xp)
        t_sim = _interp(reading_times(trial, tau_t, xp), time_s, torque_nm, xp)
        gain, offset = sensor_errors(trial, d_sim, t_sim, xp)
        r_d = (gain * d_sim - trial.d_meas) * trial.d_weight
        r_t = (t_sim + offset - trial.t2_meas) * trial.t_weight
        return xp.concatenate([r_d.ravel(), r_t.ravel()])


def sensor_errors(trial: TrialData, d_sim, t_sim, xp=jnp):
    """The sensor errors that fit a trial best at this simulation: ``(gain (3,), offset (5,))``.

    A torque sensor reads ``T + offset`` (a bias left after taring, ``experiments/sensors.py``), a
    draw-wire sensor ``gain * d`` (zeroed at the strapping pose: no offset).  Both enter the
    residual linearly, so they are eliminated in closed form (variable projection): the offset is
    the weighted mean of measured minus simulated torque, the gain the weighted least-squares ratio
    of measured to simulated displacement with the datasheet's prior around 1 (precision
    ``trial.sensor_model[1]``: a locked slider hardly moves and would otherwise fit its noise with
    any gain).  The fit's unknowns then see the residual at the best sensor errors, their Jacobian
    (exact or by central differences of this residual) is the projected one, and the intervals
    account for the eliminated parameters.  (The gain's prior row is not added to the cost: with
    the datasheet's 0.1 % it moves the cost by less than one unit.)  ``(1, 0)`` where
    ``trial.sensor_model`` is None or switches them off; channels without weight get ``(1, 0)``.
    """
    if trial.sensor_model is None:
        return 1.0, 0.0
    on, lam = trial.sensor_model[0], trial.sensor_model[1]
    wd2, wt2 = trial.d_weight ** 2, trial.t_weight ** 2
    n_t = xp.sum(wt2, axis=0)
    offset = on * xp.sum(wt2 * (trial.t2_meas - t_sim), axis=0) / xp.where(n_t > 0, n_t, 1.0)
    den = xp.sum(wd2 * d_sim * d_sim, axis=0) + lam
    gain = xp.where(lam > 0, (xp.sum(wd2 * d_sim * trial.d_meas, axis=0) + lam) / xp.where(lam > 0, den, 1.0), 1.0)
    return gain, offset


def trial_prelude(sim: Simulator, layout: FitLayout) -> TrialPrelude:
    names = layout.trial_names()
    lo, hi = bounds(names)
    return TrialPrelude(tuple(n for n in names if n not in OFFSET_NAMES),
                        np.array([i for i, n in enumerate(names) if n not in OFFSET_NAMES], dtype=int),
                        {n: names.index(n) for n in OFFSET_NAMES if n in names}, lo, hi,
                        np.array(sim.idx.slider_qpos[:3]))


def make_trial_residual(sim: Simulator, layout: FitLayout, cfg: SimConfig):
    """``residual(u_trial, trial) -> (M*8,)`` for one trial; pure, jit/vmap/jacfwd-able.

    Parameters that are not fitted come from ``trial.base``.
    """
    pre = trial_prelude(sim, layout)

    def residual(u, trial: TrialData):
        x, p = pre.physical(u, trial)
        q_ref, qd_ref = pre.reference(x, p, trial)
        traj = sim.rollout(p, trial.cond, q_ref, qd_ref, cfg)
        return pre.measurement_residual(x, trial, traj.time_s, traj.qpos, traj.torque_sensor_nm)

    return residual


@dataclasses.dataclass(frozen=True)
class GaussianPrior:
    """Gaussian prior on physical values: ``(x - mean) / std`` rows appended to the residual."""
    mean: np.ndarray      # (n,) over the global u layout; NaN = no prior
    std: np.ndarray

    def residual(self, x: np.ndarray) -> np.ndarray:
        m = np.isfinite(self.mean)
        return ((x - self.mean) / self.std)[m]

    def jacobian(self, dx_du: np.ndarray) -> np.ndarray:
        m = np.isfinite(self.mean)
        J = np.zeros((int(m.sum()), self.mean.size))
        J[np.arange(int(m.sum())), np.flatnonzero(m)] = dx_du[m] / self.std[m]
        return J


def assemble(layout: FitLayout, r_trials: np.ndarray, J_trials: np.ndarray | None = None):
    """Stack per-trial residuals (and Jacobian blocks) into the global ``r`` (N,) and ``J`` (N, n)."""
    r = np.asarray(r_trials).reshape(-1)
    if J_trials is None:
        return r, None
    n_t, R, k = J_trials.shape
    J = np.zeros((n_t * R, layout.size))
    for i in range(n_t):
        J[i * R:(i + 1) * R, layout.trial_columns(i)] = J_trials[i]
    return r, J
