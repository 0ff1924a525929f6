"""MJX against C MuJoCo: the same 2 s rollouts, custom forces included, agree to 1e-6 in qpos (float64)."""

import jax
import numpy as np
import pytest
from conftest import fast_reference, stack_conditions

from coexos_id.physics import reference

# Two conditions covering every force: III (both cuffs, all passive joints free:
# springs, friction, stops, tissue, girdle) and IV (everything locked).
EXPERIMENTS = ("III", "IV")


@pytest.fixture(scope="module")
def parity_runs(sim, default_params, sim_config, batched_rollout):
    specs = []
    for e in EXPERIMENTS:
        spec, q, qd = fast_reference(sim, e, seconds=2.0, elbow_deg=150.0)
        specs.append(spec)
    mjx_out = jax.tree.map(np.asarray, batched_rollout(default_params, stack_conditions(specs), q, qd, sim_config))
    c_out = [reference.rollout_c(sim, default_params, s.condition(), q, qd, sim_config) for s in specs]
    return mjx_out, c_out


@pytest.mark.parametrize("k", range(len(EXPERIMENTS)), ids=EXPERIMENTS)
def test_mjx_matches_c_mujoco(parity_runs, k, sim):
    mjx_out, c_out = parity_runs
    qpos_mjx, c = mjx_out.qpos[k], c_out[k]
    assert qpos_mjx.shape == c.qpos.shape and qpos_mjx.shape[0] == int(2.0 / sim.log_dt)
    np.testing.assert_allclose(qpos_mjx, c.qpos, atol=1e-6, rtol=0)
    np.testing.assert_allclose(mjx_out.torque_sensor_nm[k], c.torque_sensor_nm, atol=1e-6, rtol=0)
    np.testing.assert_allclose(mjx_out.tissue_force_n[k], c.tissue_force_n, atol=1e-6, rtol=0)


def test_parity_runs_exercise_the_physics(parity_runs, sim):
    """Guard against a vacuous parity: the passive joints and the tissue actually moved."""
    mjx_out, _ = parity_runs
    released = mjx_out.qpos[0][:, list(sim.idx.slider_qpos)]
    locked = mjx_out.qpos[1][:, list(sim.idx.slider_qpos)]
    assert np.ptp(released[:, 2]) > 5e-3            # P3 slid more than 5 mm
    assert np.abs(locked).max() < 1e-3              # locks hold within 1 mm
    assert np.abs(mjx_out.tissue_force_n[0]).max() > 5.0
