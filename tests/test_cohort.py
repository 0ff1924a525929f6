"""Synthetic cohorts: priors, sensor models, the generator's output and its reproducibility.

The cohorts run on the native engine (the default on a CPU: nothing compiles); one MJX program
(1 kHz rollout of a 2.8 s trial) is compiled for the one test whose subject it is, that both
engines make the same cohort.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from coexos_id.cli import main as cli
from coexos_id.data import align, cohort, datasets, population, trialio
from coexos_id.experiments import sensors
from coexos_id.model import params, units

BUNDLED = Path(__file__).resolve().parent.parent / "datasets" / "bundled"
SHORT = dict(protocol=(cohort.TrialPlan("I_p90", "I", plane_deg=90.0),
                       cohort.TrialPlan("IV_locked", "IV", released=False)),
             speed_deg_s=90.0, settle_s=0.1, hold_s=0.2)


# ---------------------------------------------------------------------------
# Sensor models (pure NumPy)

def test_quantisation_and_noise_levels():
    rng = np.random.default_rng(0)
    enc = sensors.Encoder(bits=19)
    q = rng.uniform(-1, 2, 10000)
    r = sensors.encoder_rad(q, enc)
    assert np.max(np.abs(r - q)) <= enc.lsb_rad / 2 + 1e-15
    assert np.allclose(np.round(r / enc.lsb_rad), r / enc.lsb_rad)
    spec = sensors.TorqueSensor(noise_sd_nm=0.05, bias_sd_nm=0.0, lsb_nm=0.0)
    meas, bias = sensors.torque_sensor_nm(np.zeros((20000, 5)), rng, spec)
    assert np.all(bias == 0) and np.std(meas, axis=0) == pytest.approx(np.full(5, 0.05), rel=0.05)
    dw = sensors.DrawWire(noise_sd_m=0.0, gain_error_sd=0.0, resolution_m=5e-5)
    d, gain = sensors.draw_wire_m(np.linspace(0, 0.1, 777)[:, None], rng, dw)
    assert np.all(gain == 1) and np.all(np.abs(d[:, 0] - np.linspace(0, 0.1, 777)) <= 2.5e-5 + 1e-15)


def test_sample_applies_the_delay_and_delays_are_drawn_in_range():
    t = np.arange(0, 2, 1e-3)
    x = 3.0 * t                                               # a ramp: interpolation is exact
    ts = np.arange(0.1, 1.9, 0.01)
    np.testing.assert_allclose(sensors.sample(t, x, ts, 0.0123), 3.0 * (ts - 0.0123), atol=1e-12)
    rng = np.random.default_rng(1)
    timing = sensors.Timing()
    d = [sensors.draw_delays(rng, timing) for _ in range(2000)]
    dw = np.array([x[sensors.DRAW_WIRE] for x in d])
    tq = np.array([x[sensors.TORQUE] for x in d])
    assert np.all(np.abs(dw) <= timing.draw_wire_offset_max_s) and dw.std() > 0.5 * timing.draw_wire_offset_max_s
    assert tq.mean() == pytest.approx(timing.torque_delay_mean_s, abs=1e-4)
    assert all(x[sensors.ENCODER] == 0.0 for x in d)


def test_measure_resamples_at_the_requested_rate():
    t = np.arange(0, 3.0005, 1e-3)
    z = np.zeros((t.size, 5))
    m = sensors.measure(t, z, z, z, np.zeros((t.size, 3)), 100.0, np.random.default_rng(0))
    assert m.time_s.size == 301 and np.allclose(np.diff(m.time_s), 0.01)


# ---------------------------------------------------------------------------
# Population spreads and anthropometrics (no simulation)

def test_cohort_anthropometrics_match_the_paper_mean_and_spread():
    cfg = cohort.CohortConfig(participants=1, measurement=population.MeasurementError.exact())
    people = [population.draw_participant(population.rng_for(5, 1, k, 0), f"P{k}", cfg) for k in range(300)]
    h = np.array([p.height_m for p in people])
    w = np.array([p.weight_kg for p in people])
    assert h.mean() == pytest.approx(1.77, abs=0.01) and h.std() == pytest.approx(0.065, rel=0.15)
    assert w.mean() == pytest.approx(72.0, abs=2.0) and 5.0 < w.std() < 12.0
    assert np.corrcoef(h, w)[0, 1] > 0.3                     # taller people are heavier (BMI model)
    lo_hi = {n: params.bounds(n) for n in population.participant_names()}
    for p in people[:50]:
        assert set(p.parameters) == set(population.participant_names())
        assert all(lo_hi[n][0] <= v <= lo_hi[n][1] for n, v in p.parameters.items())
        assert p.info.height_m == round(p.height_m, 3)        # exact measurement: the truth, rounded
    # l0 follows stature (paper: 180 mm at the mean 177 cm), with individual spread
    l0 = np.array([p.parameters["shoulder.l0_m"] for p in people])
    assert l0.mean() == pytest.approx(0.18, abs=0.003) and np.corrcoef(h, l0)[0, 1] > 0.4


def test_device_spread_is_shared_and_keeps_datasheet_values():
    dev = population.draw_device(population.rng_for(9, 0))
    default = params.to_flat(params.default_params())
    assert set(dev) == set(population.device_names())
    for n, v in dev.items():
        if n.endswith("armature_kg_m2"):
            assert v == default[n]                            # from datasheets, not drawn
    moved = [n for n in dev if not n.endswith("armature_kg_m2") and dev[n] != default[n]]
    assert len(moved) >= len(dev) - 5                         # everything else is drawn
    assert population.draw_device(population.rng_for(9, 0)) == dev       # pure given the seed


def test_every_parameter_has_a_spread():
    for n in params.flat_names():
        assert population.spread_for(n, population.SPREADS) is not None, n


# ---------------------------------------------------------------------------
# Generated cohorts (one compile, three short runs)

@pytest.fixture(scope="module")
def cohorts(tmp_path_factory):
    base = tmp_path_factory.mktemp("cohort")
    cfg = cohort.CohortConfig(participants=1, seed=11, **SHORT)
    a = cohort.simulate_cohort(cfg, base / "a")
    b = cohort.simulate_cohort(cfg, base / "b")
    ideal = cohort.simulate_cohort(dataclasses.replace(cfg, sensors=sensors.SensorModel.ideal()), base / "ideal")
    return a, b, ideal


def test_generated_dataset_validates_and_shows_the_paper_behaviour(cohorts):
    a, _, _ = cohorts
    assert datasets.validate(a.dataset) == []
    ds = datasets.load(a.dataset)
    assert [t.id for t in ds.manifest.trials] == ["P01_I_p90", "P01_IV_locked"]
    exp1, exp4 = ds.trial("P01_I_p90"), ds.trial("P01_IV_locked")
    assert exp1.info.locked == ("P1", "P2") and exp4.info.locked == ("P1", "P2", "P3", "P4", "R_ua", "R_fa")
    assert exp1.d_m[:, 2].max() > 0.03                        # P3 follows the GH on elevation
    assert np.abs(exp1.d_m[:, :2]).max() < 1e-3                # P1, P2 locked in Experiment I
    assert np.abs(exp4.d_m).max() < 1e-3                       # all locked in Experiment IV
    assert np.degrees(exp1.angles_rad[:, 1]).max() == pytest.approx(120.0, abs=1.0)
    assert exp1.time_s.size == pytest.approx(exp1.time_s[-1] * 100.0 + 1, abs=1)
    assert exp1.info.streams["draw_wire"].columns == ("d1_m", "d2_m", "d3_m")
    assert exp1.info.streams["draw_wire"].delay_s is None       # no sync channel: unknown (truth.json has it)


def test_truth_file_layout_and_loading(cohorts):
    a, _, _ = cohorts
    doc = json.loads(a.truth.read_text())
    assert doc["format"] == cohort.TRUTH_FORMAT and a.truth.parent == a.dataset.parent
    assert list(doc["device"]["parameters"]) == population.device_names()
    assert list(doc["participants"]) == ["P01"]
    entries = doc["participants"]["P01"]["parameters"]
    assert list(entries) == population.participant_names()
    for n, e in {**doc["device"]["parameters"], **entries}.items():
        assert e["unit"] == units.unit_of(n) and math.isfinite(e["value"])
    truth = cohort.load_truth(a.truth)
    flat = params.to_flat(truth["P01"])
    for n, e in entries.items():
        assert flat[n] == pytest.approx(e["value"], rel=1e-12)
    assert set(doc["trials"]) == {"P01_I_p90", "P01_IV_locked"}
    assert set(doc["trials"]["P01_I_p90"]["delays_s"]) == set(sensors.STREAMS)
    # the manifest holds what was measured: close to, not equal to, the truth
    part = datasets.load(a.dataset).manifest.participant("P01")
    assert part.l0_m == pytest.approx(entries["shoulder.l0_m"]["value"], abs=0.02)
    assert part.upper_arm_length_m == pytest.approx(entries["arm.upper_arm_length_m"]["value"], abs=0.025)


def test_same_seed_gives_byte_identical_files(cohorts):
    a, b, _ = cohorts
    files_a = sorted(p.relative_to(a.dataset.parent) for p in a.dataset.parent.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b.dataset.parent) for p in b.dataset.parent.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) == 4          # manifest, 2 trials, truth
    for rel in files_a:
        assert (a.dataset.parent / rel).read_bytes() == (b.dataset.parent / rel).read_bytes(), rel


def test_sensor_models_in_the_files_match_the_recorded_truth(cohorts):
    """Noisy minus ideal files: the torque bias, draw-wire delay and gain that truth.json records."""
    a, _, ideal = cohorts
    truth = json.loads(a.truth.read_text())
    assert truth["participants"] == json.loads(ideal.truth.read_text())["participants"]   # same people
    ds_n, ds_i = datasets.load(a.dataset), datasets.load(ideal.dataset)
    tid = "P01_I_p90"
    n, i = ds_n.trial(tid), ds_i.trial(tid)
    sens = truth["trials"][tid]
    bias = np.array([sens["torque_bias_nm"][j] for j in ("R1", "R2", "R3", "R4", "R5")])
    diff = (n.torques_nm - i.torques_nm).mean(axis=0)
    np.testing.assert_allclose(diff, bias, atol=0.03)        # noise 0.05/sqrt(277) + a 2 ms delay
    est = align.estimate_delay_pair(n.time_s, i.d_m[:, 2], n.d_m[:, 2])
    assert est.reliable and est.delay_s == pytest.approx(sens["delays_s"]["draw_wire"], abs=5e-4)
    gain = np.polyfit(i.d_m[:, 2], align.shift_stream(n.time_s, n.d_m[:, 2], est.delay_s), 1)[0]
    assert gain == pytest.approx(sens["draw_wire_gain"]["d3_m"], abs=3e-3)
    lsb = sensors.Encoder().lsb_rad
    assert np.max(np.abs(n.angles_rad - i.angles_rad)) <= lsb / 2 + 1e-12


def test_native_and_mjx_make_the_same_cohort(tmp_path):
    """Two participants x two trials: one native call of four lanes against MJX's loop; ideal sensors, so the
    files hold the simulated signals (resampled to 100 Hz).  Measured: 1e-12 of each column's scale."""
    cfg = cohort.CohortConfig(participants=2, seed=5, sensors=sensors.SensorModel.ideal(), timestep_s=1e-3,
                              **{**SHORT, "phi_peak_deg": 60.0})          # shorter trials: 45 -> 60 -> 45 deg
    # (1 ms: the engines' parity does not depend on the step, and MJX's loop costs steps)
    lines = []
    nat = cohort.simulate_cohort(cfg, tmp_path / "native", backend="native", progress=lines.append)
    mjx = cohort.simulate_cohort(cfg, tmp_path / "mjx", backend="mjx", batch="loop")
    assert lines[-1].startswith("  trials 1-4 of 4:") and "(native)" in lines[-1], lines
    assert nat.truth.read_bytes() == mjx.truth.read_bytes()
    ds_n, ds_m = datasets.load(nat.dataset), datasets.load(mjx.dataset)
    ids = [t.id for t in ds_n.manifest.trials]
    assert ids == [t.id for t in ds_m.manifest.trials] and len(ids) == 4
    for t in ds_n.manifest.trials:
        a, _ = trialio.read_trial(nat.dataset / t.file)
        b, _ = trialio.read_trial(mjx.dataset / t.file)
        assert list(a) == list(b)
        for c in a:
            np.testing.assert_allclose(a[c], b[c], rtol=0, atol=1e-9 * max(np.abs(b[c]).max(), 1e-12),
                                       err_msg=f"{t.id} {c}")


def test_the_generators_torques_converge_with_its_step_and_the_draws_do_not_move(tmp_path):
    """The same cohort at 1, 0.25 and 0.125 ms (ideal sensors, so the files hold the simulated signals): the
    people and every trial's record are the seed's whatever the step, and the torques at 1 ms are much farther
    from 0.125 ms than those at 0.25 ms.  Measured: 1 ms is 10.7x farther in squares (the drives' torque where a
    ramp starts or stops, up to 1.7 sigma RMS in a 90 deg/s trial; datasets/README.md, "Simulation")."""
    out = {}
    for dt in (1e-3, 2.5e-4, 1.25e-4):
        cfg = cohort.CohortConfig(participants=1, seed=5, sensors=sensors.SensorModel.ideal(), timestep_s=dt, **SHORT)
        res = cohort.simulate_cohort(cfg, tmp_path / f"{dt:g}")
        doc = json.loads(res.truth.read_text())
        assert doc["generator"]["timestep_s"] == dt
        out[dt] = doc, {t.id: trialio.read_trial(res.dataset / t.file)[0]
                        for t in datasets.load(res.dataset).manifest.trials}
    drawn = lambda doc: (doc["device"], doc["participants"], doc["trials"])
    assert drawn(out[1e-3][0]) == drawn(out[1.25e-4][0]) == drawn(out[2.5e-4][0])
    ref = out[1.25e-4][1]
    far = lambda dt: sum(float(np.sum((out[dt][1][tid][c] - ref[tid][c]) ** 2)) / 0.05 ** 2
                         for tid in ref for c in trialio.TORQUES)
    assert set(ref) == {"P01_I_p90", "P01_IV_locked"}
    assert far(1e-3) > 4.0 * far(2.5e-4) > 0.0, (far(1e-3), far(2.5e-4))
    with pytest.raises(ValueError, match="timestep_s = 0.0003"):
        cohort.CohortConfig(timestep_s=3e-4)


def test_simulate_cohort_command_refuses_to_overwrite(cohorts, tmp_path, capsys):
    a, _, _ = cohorts
    out = a.dataset.parent
    argv = ["simulate-cohort", "--participants", "1", "--seed", "11", "--out", str(out), "--backend", "native"]
    assert cli.main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:              # argparse's usage error: exit 2, the option named
        cli.main(["simulate-cohort", "--participants", "0", "--seed", "1", "--out", str(tmp_path)])
    assert e.value.code == 2 and "--participants: 0 is outside 1..10000" in capsys.readouterr().err


def test_plot_command_writes_a_png(cohorts, tmp_path):
    a, _, _ = cohorts
    out = tmp_path / "trial.png"
    assert cli.main(["plot", str(a.dataset / "trials" / "P01_I_p90.parquet"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    assert cli.main(["plot", str(a.dataset / "trials" / "P01_I_p90.parquet"), "--out", str(out)]) == 2


# ---------------------------------------------------------------------------
# The bundled dataset

def test_bundled_dataset_is_valid_small_and_has_its_truth():
    root = BUNDLED / cohort.DATASET_DIR
    assert datasets.validate(root) == []
    size = sum(p.stat().st_size for p in BUNDLED.rglob("*") if p.is_file())
    assert size < 10 * 2**20
    ds = datasets.load(root)
    truth = cohort.load_truth(BUNDLED / cohort.TRUTH)
    assert set(truth) == {p.id for p in ds.manifest.participants}
    for t in ds.manifest.trials:
        assert t.sample_rate_hz == 100.0 and trialio.read_trial(root / t.file)[1]["seed"] == 2018
