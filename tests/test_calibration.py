"""The default parameters reproduce the paper's reported figures (datasets/calibration/README.md)."""

import jax
import numpy as np
import pytest

from coexos_id import experiments, kinematics, protocol
from coexos_id.physics import default_sim_config
from coexos_id.sim import Simulator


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


def test_experiment_ii_d1_d2_ranges_follow_eq6(paper_runs, default_params):
    """Paper §5, Experiment II (every passive joint released, upper arm strapped): "the variation ranges
    of d1,m and d2,m were consistent with those of d1 and d2" (Eq. 6), P1 moving most in the 0 deg plane
    and P2 in the 90 deg plane. Eq. 6 over 45-120 deg: d1 55.6 mm, d2 23.4 mm. The session-7 default
    P1 (2,000 N/m, unconstrained: Experiment I locks P1/P2) gave 15 mm."""
    sim = paper_runs[0]
    run = jax.jit(sim.rollout)
    phi = np.linspace(45.0, 120.0, 301)
    d1_eq6, d2_eq6 = (np.ptp(x) for x in kinematics.passive_d12_mm(phi))
    got = {}
    for plane, j in ((0.0, 0), (90.0, 1)):
        spec = protocol.experiment("II", plane_deg=plane)
        q, qd, phase = protocol.reference(spec, sim.dt)
        traj = run(default_params, spec.condition(), q, qd, default_sim_config())
        cycle = phase[::sim.substeps][: traj.time_s.shape[0]] >= 3
        d = np.asarray(traj.qpos[:, sim.idx.slider_qpos[j]])[cycle] * 1e3
        got[plane] = float(np.ptp(d))
    print(f"Experiment II: d1 range (0 deg plane) {got[0.0]:.1f} mm (Eq. 6: {d1_eq6:.1f}), "
          f"d2 range (90 deg plane) {got[90.0]:.1f} mm (Eq. 6: {d2_eq6:.1f})")
    assert got[0.0] == pytest.approx(d1_eq6, rel=0.10)
    assert got[90.0] == pytest.approx(d2_eq6, rel=0.10)
