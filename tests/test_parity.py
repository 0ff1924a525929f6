"""The native engine against MJX (float64): the two engines are one model.

Experiments I-IV and IV released (one cuff or both, the passive joints released or locked), every
phase of the protocol (settle, ramps, holds, return) at 60 deg/s with short holds (3.85 s; the
paper's 16.5 s timing costs MJX minutes on a CI core and exercises nothing more), on the right arm,
and III, IV locked and IV released on the left (the mirrored model).  Relative to each quantity's largest
magnitude over the trial:

* **Step by step over the whole trial**: from native's state at the start of every log interval
  (qpos, qvel and the tissue's Maxwell-slip state), MJX simulates that interval; its state at the
  end, its torque readings and its tissue forces match native's within 1e-9 (measured <= 6e-14).
* **Free-running**: each engine alone from the strapping pose.  Where a slider's velocity passes
  through the falling (Stribeck) part of its friction law the model itself is unstable for a few
  milliseconds and amplifies any difference about 50-fold per sample: changing every parameter by
  one ulp moves native's own trial III by up to 1.7e-7.  So over a whole trial native and MJX agree
  within 10x that sensitivity (measured per trial from three one-ulp draws of native; III: 7.5e-7
  against 3.2e-7), and within 1e-9 wherever the sensitivity is below 1e-10 (IV locked: 6.4e-14).

Until MJX's ball joint was integrated as C MuJoCo integrates it (``sim.quat_integrate``: MJX does
not turn a ball joint slower than 1e-8 rad/s), IV differed by 4e-9 within its first 50 ms.  One
compiled MJX program per arm runs both kinds (a scan of one-interval ``rollout_from`` calls).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SUBSTEPS

from coexos_id.experiments import protocol
from coexos_id.physics.native import engine
from coexos_id.physics.sim import Simulator

REL = 1e-9
SENSITIVITY_FACTOR = 10.0      # free-running deviation / one-ulp sensitivity: measured 2.3 (III)
CASES = (("I", {}), ("II", {}), ("III", {}), ("IV", {}), ("IV", {"released": True}))
IDS = ("I", "II", "III", "IV-locked", "IV-released")
FAST = {"speed_deg_s": 60.0, "settle_s": 0.1, "hold_s": 0.2}
LEFT = (2, 3, 4)    # the left arm (the mirrored model): III, IV locked and IV released
FREE = (2, 3)       # III (rounding-sensitive) and IV locked (not) also run free on MJX
FIELDS = ("qpos", "qvel", "torque_sensor_nm", "tissue_force_n")


def rel_dev(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def native_run(s, p, cond, q, qd, cfg):
    """Native trial: (Trajectory, the packed state of ``Simulator.pack_state`` at every interval start)."""
    m = engine.write_native_params(engine.native_model_for(s), p, cond, cfg, s.sex)
    z0 = engine.initial_state(m, s.initial_qpos(q[0], np))
    states, sens = engine.rollout_batch(m, z0, engine.controls(q, qd)[None], nthread=1)
    sl = engine.state_slices(m)
    at = np.concatenate([z0[None], states[0]])[::s.substeps]          # T/substeps + 1 interval starts
    packed = np.concatenate([at[:, sl["qpos"]], at[:, sl["qvel"]], at[:, sl["plugin"]]], axis=1)
    return engine.trajectory_from(m, z0, states[0], sens[0], q, s.substeps), packed


def mjx_intervals(s):
    """MJX over a trial one log interval at a time, each from its own state (``forced`` False: a free
    run) or from native's state at that interval's start (True).  One compiled program for both;
    returns (Trajectory, the packed state at each interval's end)."""
    def run(p, cond, q, qd, cfg, z_native, forced):
        def interval(z, x):
            qk, qdk, zk = x
            row, z_end = s.rollout_from(p, cond, qk, qdk, cfg, jnp.where(forced, zk, z))
            return z_end, (row, z_end)
        _, (rows, ends) = jax.lax.scan(interval, z_native[0], (q, qd, z_native[:len(q)]))
        return jax.tree.map(lambda x: x[:, 0], rows), ends
    program = jax.jit(run)
    return lambda *args: jax.tree.map(np.asarray, program(*args))


def one_ulp(p, seed: int):
    """Every parameter moved by about one ulp, up or down at random."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: np.asarray(x) * (1.0 + 2.2e-16 * rng.choice([-1.0, 1.0], np.shape(x))), p)


def parity_runs(s, p, cfg, cases, free):
    """Native trials of ``cases`` (with their one-ulp sensitivity), MJX step by step from native's
    states, and MJX free-running for the cases numbered in ``free``."""
    specs = [protocol.experiment(e, **FAST, **kw) for e, kw in cases]
    n = len(specs)
    refs = [protocol.reference(spec, s.dt)[:2] for spec in specs]
    steps = min(q.shape[0] for q, _ in refs) // s.substeps * s.substeps
    q = np.stack([r[0][:steps] for r in refs]).reshape(n, -1, s.substeps, 5)
    qd = np.stack([r[1][:steps] for r in refs]).reshape(n, -1, s.substeps, 5)
    conds = [spec.condition() for spec in specs]
    native, sensitivity = [], []
    for k, c in enumerate(conds):
        trial = lambda params: native_run(s, params, c, q[k].reshape(-1, 5), qd[k].reshape(-1, 5), cfg)
        native.append(trial(p))
        sensitivity.append([max(rel_devs(trial(one_ulp(p, seed))[0], native[k][0]).values()) for seed in range(3)])
    program = mjx_intervals(s)
    mjx_forced = [program(p, c, q[k], qd[k], cfg, native[k][1], True) for k, c in enumerate(conds)]
    mjx_free = {k: program(p, conds[k], q[k], qd[k], cfg, native[k][1], False)[0] for k in free}
    return s, specs, native, sensitivity, mjx_free, mjx_forced


@pytest.fixture(scope="module")
def runs(sim, default_params, sim_config):
    return parity_runs(sim, default_params, sim_config, CASES, FREE)


@pytest.fixture(scope="module")
def left_runs(default_params, sim_config):
    left = Simulator("left", "male", substeps=SUBSTEPS)
    return parity_runs(left, default_params, sim_config, [CASES[k] for k in LEFT], ())


def rel_devs(nat, ref) -> dict[str, float]:
    return {f: rel_dev(getattr(nat, f), getattr(ref, f)) for f in FIELDS}


@pytest.mark.parametrize("k", range(len(CASES)), ids=IDS)
def test_native_matches_mjx_step_by_step_over_a_full_trial(runs, k):
    assert_step_by_step_parity(runs, k)


@pytest.mark.parametrize("k", range(len(LEFT)), ids=[IDS[k] for k in LEFT])
def test_native_matches_mjx_step_by_step_on_the_left_arm(left_runs, k):
    assert_step_by_step_parity(left_runs, k)


def assert_step_by_step_parity(runs, k):
    s, _, native, _, _, mjx_forced = runs
    nat, z_nat = native[k]
    rows, z_mjx = mjx_forced[k]
    nq, nv = s.mj.nq, s.mj.nv
    z_next = z_nat[1:len(z_mjx) + 1]
    devs = {"qpos": rel_dev(z_mjx[:, :nq], z_next[:, :nq]), "qvel": rel_dev(z_mjx[:, nq:nq + nv], z_next[:, nq:nq + nv]),
            "tissue_state": rel_dev(z_mjx[:, nq + nv:], z_next[:, nq + nv:]),
            "torque_sensor_nm": rel_dev(nat.torque_sensor_nm, rows.torque_sensor_nm),
            "tissue_force_n": rel_dev(nat.tissue_force_n, rows.tissue_force_n)}
    assert len(z_mjx) == len(nat.time_s) > 700 and nat.time_s[-1] > 3.8
    assert np.abs(z_next[:, nq + nv:]).max() > 1e-5                       # the tissue state moved
    assert max(devs.values()) < REL, devs


@pytest.mark.parametrize("k", FREE, ids=[IDS[k] for k in FREE])
def test_free_running_engines_agree_within_the_trials_own_rounding_sensitivity(runs, k):
    _, _, native, sensitivity, mjx_free, _ = runs
    devs = rel_devs(native[k][0], mjx_free[k])
    assert max(devs.values()) < max(REL, SENSITIVITY_FACTOR * max(sensitivity[k])), (devs, sensitivity[k])
    if max(sensitivity[k]) < 1e-10:
        assert max(devs.values()) < REL, devs


def test_parity_runs_exercise_the_physics(runs):
    """Guard against a vacuous parity: the drives carry load, the passive joints and the tissue moved
    where released and strapped, the locks hold; III is rounding-sensitive, IV locked is not."""
    s, specs, native, sensitivity, _, _ = runs
    for spec, (tr, _) in zip(specs, native):
        cond = spec.condition()
        sliders = tr.qpos[:, list(s.idx.slider_qpos)]
        assert np.abs(tr.torque_sensor_nm).max() > 1.0
        for j, locked in enumerate(np.asarray(cond.lock)[:4]):
            if locked:
                assert np.ptp(sliders[:, j]) < 1e-3, (spec, j)           # a lock holds within 1 mm
        for c, strapped in enumerate(np.asarray(cond.strapped)):
            assert (np.abs(tr.tissue_force_n[:, c]).max() > 0.1) == bool(strapped), (spec, c)
    released = native[IDS.index("III")][0].qpos[:, list(s.idx.slider_qpos)]
    assert np.ptp(released[:, 2]) > 5e-3                                  # P3 slid more than 5 mm
    assert max(sensitivity[IDS.index("III")]) > 1e-9 > 1e-10 > max(sensitivity[IDS.index("IV-locked")])
