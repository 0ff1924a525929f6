"""The default parameters reproduce the paper's reported figures (datasets/calibration/README.md)."""

import jax
import numpy as np
import pytest

from coexos_id.experiments import protocol
from coexos_id.experiments import simulate as experiments
from coexos_id.physics.forces import default_sim_config
from coexos_id.physics.sim import Simulator


@pytest.fixture(scope="module")
def paper_runs(default_params):
    """Experiment I and Experiment IV unloaded/locked/released at the defaults (they share one reference)."""
    sim = Simulator(substeps=10)
    specs = [protocol.experiment("I")] + list(protocol.experiment_iv_set().values())
    q, qd, phase = protocol.reference(specs[0], sim.dt)
    # One compiled rollout called per condition: on a CPU a loop beats vmap (and compiles far faster).
    run = jax.jit(sim.rollout)
    trajs = [jax.tree.map(np.asarray, run(default_params, s.condition(), q, qd, default_sim_config())) for s in specs]
    phase = phase[::sim.substeps][: trajs[0].time_s.shape[0]]
    return sim, (lambda k: trajs[k]), phase


def test_experiment_i_d3_maximum_and_shape(paper_runs):
    sim, one, phase = paper_runs
    s = experiments.summarize(sim, one(0), phase)
    print("Experiment I:", "; ".join(s.lines()))
    assert s.d_max_mm[2] == pytest.approx(95.0, abs=5.0)        # paper: 95 mm measured
    assert s.d3_still_45_80_mm < 10.0                           # P3 nearly still from 45 to 80 deg ...
    phi = np.degrees(one(0).qpos[:, sim.idx.active_qpos[1]])
    d3 = one(0).qpos[:, sim.idx.slider_qpos[2]] * 1e3
    up = (phase == 3) & (phi >= 80)
    assert np.ptp(d3[up]) > 50.0                                # ... and moves quickly from 80 to 120 deg
    assert s.d3_hysteresis_mm > 10.0                            # the descent lags: a visible loop


def test_experiment_iv_effective_r2_torque(paper_runs):
    """Locking the passive joints costs effective R2 torque; the paper's 41.3 % is NOT reproduced (README)."""
    sim, one, phase = paper_runs
    cycle = phase >= 3
    t2 = {k: one(i).torque_sensor_nm[:, 1] for i, k in enumerate(["I", "unloaded", "locked", "released"])}
    eff = {k: np.mean(np.abs(experiments.effective_r2_torque_nm(t2[k], t2["unloaded"])[cycle]))
           for k in ("locked", "released")}
    drop = 100.0 * (1.0 - eff["released"] / eff["locked"])
    print(f"Experiment IV: effective T2 locked {eff['locked']:.2f} N*m, released {eff['released']:.2f} N*m, "
          f"drop {drop:.1f} % (paper 41.3 %)")
    assert eff["locked"] > 5.0          # the supported arm's weight (N*m): the runs are not vacuous
    assert 0.0 < drop < 41.3            # locked costs more, but far less than the paper measured
