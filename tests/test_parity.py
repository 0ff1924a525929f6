"""The native engine against MJX over whole trials (float64): the two engines are one model.

Experiments I-IV and IV released (one cuff or both, the passive joints released or locked), every
phase of the protocol (settle, ramps, holds, return) at 60 deg/s with short holds (3.85 s; the
paper's 16.5 s timing costs MJX minutes on a CI core and exercises nothing more), on the right arm:
qpos, qvel, the torque readings R1-R5 and the tissue forces of the native rollout against MJX's,
relative to each quantity's largest magnitude over the trial.  One compiled MJX program (the trials
are its lanes); the native lanes run in one ``mujoco.rollout`` call.
"""

import jax
import numpy as np
import pytest

from coexos_id.experiments import protocol
from coexos_id.physics import backend

# MJX and C MuJoCo do not round alike, and every stick-slip transition of a slider amplifies a rounding
# difference about 100-fold (test_native.py): over whole trials measured up to 8.3e-7 (III's torques); while the native engine matches C MuJoCo driven by the JAX force law to ~1e-13 (test_native.py):
# the difference is MJX's own numerics (not traced further), not the plugin's physics.
REL = 1e-5
REL_FIRST_S = 1e-7         # measured 8e-9 (IV's tissue forces; native vs the C oracle: 1e-12, test_native.py)
CASES = (("I", {}), ("II", {}), ("III", {}), ("IV", {}), ("IV", {"released": True}))
IDS = ("I", "II", "III", "IV-locked", "IV-released")
FAST = {"speed_deg_s": 60.0, "settle_s": 0.1, "hold_s": 0.2}
FIELDS = ("qpos", "qvel", "torque_sensor_nm", "tissue_force_n")


@pytest.fixture(scope="module")
def runs(sim, default_params, sim_config):
    s = sim                     # the right arm (the left one is its mirror: test_native.py, test_model.py)
    specs = [protocol.experiment(e, **FAST, **kw) for e, kw in CASES]
    refs = [protocol.reference(spec, s.dt)[:2] for spec in specs]
    q, qd = np.stack([r[0] for r in refs]), np.stack([r[1] for r in refs])
    conds = [spec.condition() for spec in specs]
    stacked = jax.tree.map(lambda *x: np.stack(x), *conds)
    mjx = jax.jit(jax.vmap(s.rollout, in_axes=(None, 0, 0, 0, None)))
    out = jax.tree.map(np.asarray, mjx(default_params, stacked, q, qd, sim_config))
    mjx_runs = [jax.tree.map(lambda x, k=k: x[k], out) for k in range(len(specs))]
    native_runs = backend.rollout_lanes(s, [default_params] * len(specs), conds, list(q), list(qd), sim_config)
    return s, specs, mjx_runs, native_runs


def rel_dev(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


@pytest.mark.parametrize("k", range(len(CASES)), ids=IDS)
def test_native_matches_mjx_over_a_full_trial(runs, k):
    s, _, mjx_runs, native_runs = runs
    nat, ref = native_runs[k], mjx_runs[k]
    assert nat.qpos.shape == ref.qpos.shape and nat.time_s[-1] > 3.8
    first = int(round(1.0 / s.log_dt))          # the first second: before the sliders' first breakaways
    devs = {f: rel_dev(getattr(nat, f)[:first], getattr(ref, f)[:first]) for f in FIELDS}
    assert max(devs.values()) < REL_FIRST_S, devs
    devs = {f: rel_dev(getattr(nat, f), getattr(ref, f)) for f in FIELDS}
    assert max(devs.values()) < REL, devs
    np.testing.assert_array_equal(nat.time_s, ref.time_s)


def test_parity_runs_exercise_the_physics(runs):
    """Guard against a vacuous parity: the drives carry load, the passive joints and the tissue moved
    where released and strapped, and the locks hold."""
    s, specs, mjx_runs, _ = runs
    for spec, tr in zip(specs, mjx_runs):
        cond = spec.condition()
        sliders = tr.qpos[:, list(s.idx.slider_qpos)]
        assert np.abs(tr.torque_sensor_nm).max() > 1.0
        for j, locked in enumerate(np.asarray(cond.lock)[:4]):
            if locked:
                assert np.ptp(sliders[:, j]) < 1e-3, (spec, j)           # a lock holds within 1 mm
        for c, strapped in enumerate(np.asarray(cond.strapped)):
            assert (np.abs(tr.tissue_force_n[:, c]).max() > 0.1) == bool(strapped), (spec, c)
    released = mjx_runs[IDS.index("III")].qpos[:, list(s.idx.slider_qpos)]
    assert np.ptp(released[:, 2]) > 5e-3                                  # P3 slid more than 5 mm
