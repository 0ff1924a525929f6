"""Jacobians of the fit's residuals: central differences on the native engine or MJX, exact JVPs on MJX.

:func:`make_batch_functions` is the one place that turns a fit's layout into its residual and
Jacobian functions; which engine and which mode follow the recipe (``backend``, ``jacobian``) and
the machine (:func:`resolve_jacobian_mode`, :func:`coexos_id.physics.backend.resolve`).
"""

from __future__ import annotations

import jax
import numpy as np

from coexos_id.identify import residuals
from coexos_id.identify.config import JACOBIAN_MODES
from coexos_id.identify.residuals import FitLayout, make_trial_residual
from coexos_id.physics import backend
from coexos_id.physics.forces import SimConfig
from coexos_id.physics.sim import Simulator


def fit_engine(backend_name: str, mode: str) -> str:
    """The fit's engine: ``physics.backend.resolve`` of the recipe's ``backend``, except that ``"auto"``
    with an exact Jacobian mode (``"vmap"``, ``"loop"``) is the engine that can give it, MJX."""
    if backend_name == "auto" and mode in ("vmap", "loop"):
        return "mjx"
    return backend.resolve(backend_name)


def resolve_jacobian_mode(mode: str, engine: str = "mjx") -> str:
    """``"auto"`` -> ``"fd"`` on a CPU or with the native engine, ``"vmap"`` on an accelerator; any
    other mode is checked and kept (the exact modes need ``engine = "mjx"``).

    On a CPU central differences are both cheaper (a rollout costs about a quarter of a JVP, and
    nothing but the residual compiles) and better for the step: on the recovery problem of
    ``tests/test_fit.py`` they reached the truth's cost in 9 iterations, where exact JVPs stalled
    above it after 14 (fit/README.md, "Jacobians").
    """
    if mode == "auto":
        return "fd" if engine == "native" or jax.default_backend() == "cpu" else "vmap"
    if mode not in JACOBIAN_MODES:
        raise ValueError(f"jacobian mode must be one of {JACOBIAN_MODES}, got {mode!r}")
    if engine == "native" and mode != "fd":
        raise ValueError(f"jacobian = {mode!r} is exact forward-mode AD, which needs backend = 'mjx' "
                         "(the native engine gives central differences: jacobian = 'fd' or 'auto')")
    return mode


def make_batch_functions(sim: Simulator, layout: FitLayout, cfg: SimConfig, mode: str = "auto",
                         fd_step: float = 1e-2, engine: str = "mjx"):
    """``residuals(U, trials) -> (n_trials, R)`` and ``jacobians(U, trials, columns=None) -> (n_trials, R, k)``.

    ``U`` is (n_trials, k): each trial's slice of ``u`` (see ``FitLayout.trial_columns``); ``columns``:
    only these of the k (central differences then take only their lanes; a block of the problem,
    ``identify/profile.py``).
    ``engine``: ``"native"`` (the C plugin: every lane one ``mujoco.rollout`` lane on all cores,
    :func:`native_lane_program`; central differences only) or ``"mjx"`` (jitted JAX programs).
    ``mode``: ``"fd"`` (the CPU default, ``"auto"``: :func:`resolve_jacobian_mode`): central
    differences of step ``fd_step`` (unconstrained units), all 2k perturbed parameter sets of all
    trials as the lanes of one batched program (:func:`lane_program`), at a truncation error of
    order ``fd_step**2`` (smooth costs only: fit/README.md, "Time step").  ``"vmap"`` batches
    the k exact JVPs (``jax.jacfwd``; for accelerators), ``"loop"`` calls one compiled JVP per
    trial and column (on a CPU XLA compiles the vmapped JVP of a long rollout very slowly, while
    a single JVP compiles in about a minute).
    """
    mode = resolve_jacobian_mode(mode, engine)
    if engine == "native":
        lanes = native_lane_program(sim, layout, cfg)
        return (lambda U, trials: lanes(np.asarray(U)[None], trials)[0],
                lambda U, trials, columns=None: central_differences_batched(lanes, U, trials, fd_step, columns))
    res = make_trial_residual(sim, layout, cfg)
    if mode == "fd":
        lanes = lane_program(res)
        return (lambda U, trials: lanes(np.asarray(U)[None], trials)[0],
                lambda U, trials, columns=None: central_differences_batched(lanes, U, trials, fd_step, columns))
    pick_columns = lambda J, columns: J if columns is None else np.asarray(J)[..., np.asarray(columns, int)]
    if mode == "vmap":
        jac = jax.jit(jax.vmap(jax.jacfwd(res)))
        return jax.jit(jax.vmap(res)), lambda U, trials, columns=None: pick_columns(jac(U, trials), columns)
    # On a CPU, vmapping a long rollout's JVP is slower than a loop and compiles for minutes:
    # one compiled residual and one compiled JVP, called per trial (and per column).
    one = jax.jit(res)
    column = jax.jit(lambda u, v, trial: jax.jvp(lambda w: res(w, trial), (u,), (v,))[1])
    pick = lambda trials, i: jax.tree.map(lambda x: x[i], trials)

    def residuals(U, trials):
        return np.stack([np.asarray(one(U[i], pick(trials, i))) for i in range(U.shape[0])])

    def jacobians(U, trials, columns=None):
        eye = np.eye(U.shape[1])
        js = range(U.shape[1]) if columns is None else columns
        return np.stack([np.stack([np.asarray(column(U[i], eye[j], pick(trials, i))) for j in js],
                                  axis=-1) for i in range(U.shape[0])])

    return residuals, jacobians


def native_lane_program(sim: Simulator, layout: FitLayout, cfg: SimConfig):
    """``lanes(U (L, n_trials, k), trials) -> (L, n_trials, R)`` on the native engine (NumPy, no JAX).

    The same residual as :func:`coexos_id.identify.residuals.make_trial_residual` -- unknowns to
    parameters, the drives' feed-forward reference, the rollout, the delayed measurement residual --
    with every (parameter set, trial) lane a lane of one ``mujoco.rollout`` call on all cores
    (:func:`coexos_id.physics.backend.rollout_lanes`); the parameters are written into pooled models,
    nothing compiles.
    """
    pre = residuals.trial_prelude(sim, layout)
    lane_bytes = lambda trial: backend.lane_bytes(backend.pool_for(sim).template, np.shape(trial.q_ref)[0])

    def lanes(U, trials):
        U = np.asarray(U, float)
        n_l, n_t = U.shape[:2]
        per_trial = [jax.tree.map(lambda a, i=i: np.asarray(a[i]), trials) for i in range(n_t)]
        jobs = [(lane, i) for lane in range(n_l) for i in range(n_t)]
        out = []
        # In batches of bounded memory (backend.LANE_BATCH_BYTES): the references and the rollout's
        # states of a whole cohort Jacobian do not fit in memory at once.
        for batch in backend.lane_batches([lane_bytes(per_trial[i]) for _, i in jobs]):
            xs, ps, refs = [], [], []
            for lane, i in (jobs[j] for j in batch):
                x, p = pre.physical(U[lane, i], per_trial[i], np)
                xs.append(x)
                ps.append(p)
                refs.append(pre.reference(x, p, per_trial[i], np))
            trajs = backend.rollout_lanes(sim, ps, [per_trial[jobs[j][1]].cond for j in batch],
                                          [q for q, _ in refs], [qd for _, qd in refs], cfg)
            out += [pre.measurement_residual(x, per_trial[jobs[j][1]], tr.time_s, tr.qpos, tr.torque_sensor_nm, np)
                    for j, x, tr in zip(batch, xs, trajs)]
        return np.stack(out).reshape(n_l, n_t, -1)

    return lanes


def lane_program(res):
    """``lanes(U (L, n_trials, k), trials) -> (L, n_trials, R)``: ``res`` on L parameter sets of every trial.

    Two nested vmaps -- trials inside, parameter sets ("lanes") outside -- in one jitted program.
    On this CPU the shape matters (measured, mechanism not traced; fit/README.md, "Batched central
    differences"):
    8 lanes x 2 trials of Experiments I and III ran 14x faster per rollout than one trial alone
    (MJX on a CPU is dispatch-bound at batch 1), but with a batch axis of size 1, or one flat vmap,
    the same program ran 30-60x *slower* than the loop.  So both axes are padded to at least 2
    (the copies' results are dropped).  One compile per shape.
    """
    f = jax.jit(jax.vmap(jax.vmap(res), in_axes=(0, None)))
    return lambda U, trials: call_padded(f, (U,), trials)


def call_padded(f, lane_args, trials):
    """``f(*lane_args, trials)`` with the lane and trial axes padded to at least 2 (see :func:`lane_program`).

    ``lane_args``: arrays (L, n_trials, ...); ``trials``: a pytree of (n_trials, ...) arrays.  Every
    output is cut back to ``[:L, :n_trials]``.
    """
    lane_args = [np.asarray(a) for a in lane_args]
    n_l, n_t = lane_args[0].shape[:2]
    if n_t < 2:
        lane_args = [np.concatenate([a, a[:, -1:]], axis=1) for a in lane_args]
        trials = jax.tree.map(lambda a: np.concatenate([a, a[-1:]]), trials)
    if n_l < 2:
        lane_args = [np.concatenate([a, a[-1:]]) for a in lane_args]
    return jax.tree.map(lambda y: np.asarray(y)[:n_l, :n_t], f(*lane_args, trials))


def central_differences_batched(lanes, U, trials, step: float, columns=None) -> np.ndarray:
    """:func:`central_differences` with all 2k evaluations as lanes of one call of :func:`lane_program`
    (``columns``: only these of the k, 2 lanes each)."""
    U = np.asarray(U, float)
    eye = np.eye(U.shape[1])
    if columns is not None:
        eye = eye[np.asarray(columns, int)]
    k = eye.shape[0]
    E = np.concatenate([eye, -eye]) * step
    R = np.asarray(lanes(U[None] + E[:, None, :], trials))
    return np.stack([(R[j] - R[k + j]) / (2 * step) for j in range(k)], axis=-1)


def central_differences(residuals, U, trials, step: float) -> np.ndarray:
    """``(n_trials, R, k)`` central differences of ``residuals(U, trials)`` at ``step`` (unconstrained units).

    Each trial depends only on its own row of ``U``, so moving column ``j`` of every row at once
    gives every trial's column ``j``: 2k batch evaluations, whatever the number of trials.
    """
    U = np.asarray(U, float)
    cols = []
    for j in range(U.shape[1]):
        E = np.zeros_like(U)
        E[:, j] = step
        cols.append((np.asarray(residuals(U + E, trials)) - np.asarray(residuals(U - E, trials))) / (2 * step))
    return np.stack(cols, axis=-1)
