"""The default parameters reproduce the paper's reported figures (datasets/calibration/README.md)."""

import numpy as np
import pytest

from coexos_id.experiments import protocol
from coexos_id.experiments import simulate as experiments
from coexos_id.physics import backend
from coexos_id.physics.forces import default_sim_config
from coexos_id.physics.sim import Simulator


@pytest.fixture(scope="module")
def paper_runs(default_params):
    """Experiment I and Experiment IV unloaded/locked/released at the defaults (they share one reference)."""
    sim = Simulator(substeps=10)
    specs = [protocol.experiment("I")] + list(protocol.experiment_iv_set().values())
    q, qd, phase = protocol.reference(specs[0], sim.dt)
    # The native engine (MJX agrees to 1e-9, tests/test_native.py): the four conditions are four lanes of one call.
    n = len(specs)
    trajs = backend.rollout_lanes(sim, [default_params] * n, [s.condition() for s in specs], [q] * n, [qd] * n,
                                  default_sim_config())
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


# ---------------------------------------------------------------------------
# The simulate entry point on both engines

def test_simulate_gives_the_same_trial_on_native_and_mjx(default_params):
    """``experiments.simulate`` (what ``coexos-id simulate`` runs) on both backends: the same trajectory to
    1e-9 of each signal's scale (a short Experiment III: both cuffs strapped, passive joints released)."""
    spec = protocol.experiment("III", speed_deg_s=90.0, settle_s=0.01, hold_s=0.02, phi_start_deg=5.0,
                               phi_peak_deg=15.0)
    sim, nat, phase = experiments.simulate(spec, default_params, backend="native")
    _, mjx, phase_mjx = experiments.simulate(spec, default_params, backend="mjx")
    np.testing.assert_array_equal(phase, phase_mjx)
    for f in ("time_s", "qpos", "qvel", "q_ref", "torque_sensor_nm", "tissue_force_n"):
        a, b = getattr(nat, f), getattr(mjx, f)
        assert isinstance(a, np.ndarray) and a.shape == b.shape, f
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.abs(b).max(), err_msg=f)
    assert np.abs(nat.tissue_force_n).max() > 1.0            # not vacuous: both cuffs carry the arm


def test_simulate_command_on_the_native_engine(tmp_path, capsys):
    from coexos_id.cli import main as cli
    from coexos_id.data import trialio
    out = tmp_path / "trial.parquet"
    assert cli.main(["simulate", "--experiment", "I", "--speed", "90", "--backend", "native", "--out", str(out)]) == 0
    cols, meta = trialio.read_trial(out)
    assert meta["source"] == "coexos-id simulate" and cols["time_s"].size > 100
    assert "P3 travel" in capsys.readouterr().out
    with pytest.raises(SystemExit):                                                  # not an engine
        cli.main(["simulate", "--backend", "gpu", "--out", str(out)])
