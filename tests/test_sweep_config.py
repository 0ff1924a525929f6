"""Sweep configuration, sampling designs and metric maths: no rollout is compiled here.

Every bad configuration must fail before any compute with a message naming the
key; designs must have the properties their names promise; the metric
reductions must give known answers on signals whose answers are known.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coexos_id.cli import main as cli
from coexos_id.model import names
from coexos_id.physics.sim import Trajectory
from coexos_id.sweep import config as sc
from coexos_id.sweep import design, plan
from coexos_id.sweep import metrics as sm
from coexos_id.sweep import schema
from coexos_id.sweep import run as sweep

ROOT = Path(__file__).resolve().parent.parent

GOOD = """
[sweep]
design = "lhs"
n_samples = 8
seed = 3

[parameters]
"sliders.P3.stiffness_n_per_m" = { range = [50.0, 500.0], unit = "N/m" }
"arm.upper_arm_mass_kg" = { range = [1.0, 4.0], unit = "kg" }

[[experiments]]
name = "I"

[run]
x64 = true
"""


def parse(text: str) -> sc.SweepConfig:
    return sc.parse_config(text, "sweep.toml")


def error_of(text: str) -> str:
    with pytest.raises(sc.SweepConfigError) as e:
        parse(text)
    return str(e.value)


def test_good_config_parses():
    cfg = parse(GOOD)
    assert cfg.names == ("sliders.P3.stiffness_n_per_m", "arm.upper_arm_mass_kg")
    assert cfg.labels == ("I",) and design.n_total(cfg) == 8 and cfg.run.x64


@pytest.mark.parametrize("old, new, key, words", [
    ('"sliders.P3.stiffness_n_per_m"', '"sliders.P9.stiffness_n_per_m"', 'parameters."sliders.P9.stiffness_n_per_m"',
     "unknown parameter"),
    ("[50.0, 500.0]", "[100.0, 100.0]", '"] range:', "empty range"),
    ("[50.0, 500.0]", "[500.0, 50.0]", '"] range:', "lo = 500 > hi = 50"),
    ('unit = "N/m"', 'unit = "N/mm"', '"] unit:', "multiply by 1000"),
    ('unit = "kg"', 'unit = "g"', '[parameters."arm.upper_arm_mass_kg"] unit', "divide by 1000"),
    (', unit = "N/m" }', ' }', '"] unit:', "missing"),
    ("[50.0, 500.0]", "[50.0, 5e4]", "range[1]", "outside the physical range [0, 20000]"),
    ("[1.0, 4.0]", "[0.1, 4.0]", '[parameters."arm.upper_arm_mass_kg"] range[0]', "outside the physical range"),
    ('range = [50.0, 500.0]', 'values = []', '"] values:', "empty list"),
    ('range = [50.0, 500.0]', 'values = [1.0], range = [1.0, 2.0]', 'parameters."sliders.P3.stiffness_n_per_m"',
     "exactly one of"),
    ('name = "I"', 'name = "V"', "[experiments[0]] name", "unknown experiment"),
    ('name = "I"', 'name = "I"\nreleased = true', "experiments[0]", "Experiment IV only"),
    ('name = "I"', 'name = "I"\nspeed_deg_s = 500.0', "experiments[0]", "speed_deg_s"),
    ('name = "I"', 'name = "I"\nwobble = 1', "[experiments[0]] unknown key(s) ['wobble']", "unknown key"),
    ('name = "I"', 'name = "I"\nseconds = 1.5', "experiments[0]", "metric window"),
    ('design = "lhs"\nn_samples = 8', 'design = "sobol"\nn_samples = 12', "[sweep] n_samples",
     "power of two; use 8 or 16"),
    ('design = "lhs"', 'design = "grid"', "[sweep] n_samples", "remove n_samples"),
    ('design = "lhs"', 'design = "halton"', "[sweep] design", "choose one of"),
    ("x64 = true", "x64 = true\nchunk_size = 0", "[run] chunk_size", "integer >= 1"),
    ("x64 = true", 'x64 = true\nbackend = "gpu"', "[run] backend", "choose one of"),
    ("x64 = true", "x64 = true\nmemory_fraction = 2.0", "[run] memory_fraction", "must be <= 0.95"),
    ("seed = 3", "seed = 3\nsubsteps = 0", "[sweep] substeps", "must be >= 1"),
    ("[run]", "[runn]", "runn", "unknown key"),
])
def test_bad_configs_name_the_key(old, new, key, words):
    assert old in GOOD
    text = GOOD.replace(old, new, 1)
    msg = error_of(text)
    assert msg.startswith("sweep.toml: ") and key in msg and words in msg, msg


def test_grid_needs_steps_and_duplicate_labels_are_refused():
    text = GOOD.replace('design = "lhs"\nn_samples = 8', 'design = "grid"')
    assert "steps" in error_of(text)
    text = GOOD + '\n[[experiments]]\nname = "II"\nlabel = "I"\n'
    assert "[experiments[1]] label" in error_of(text)


def test_toml_syntax_and_missing_file(tmp_path):
    assert "not valid TOML" in error_of("[sweep\n")
    with pytest.raises(sc.SweepConfigError, match="no such sweep file"):
        sc.load_config(tmp_path / "nope.toml")


def test_example_configs_load():
    files = sorted((ROOT / "fit" / "sweeps").glob("*.toml"))
    assert len(files) >= 3
    for f in files:
        cfg = sc.load_config(f)
        assert design.n_total(cfg) == len(design.design(cfg)) > 0


# ---------------------------------------------------------------------------
# Memory: refused before any compile

def small_problem_config(extra_run: str, backend: str = "auto") -> sc.SweepConfig:
    return parse(GOOD.replace("x64 = true", f'x64 = true\nbackend = "{backend}"\n' + extra_run))


def test_backend_choices_are_the_engines():
    from coexos_id.physics import backend
    assert sc.RunSettings().backend == "auto" and schema.BACKENDS == backend.BACKENDS
    cpu = jax.default_backend() == "cpu"
    assert plan.build_inputs(parse(GOOD)).backend == backend.resolve("auto") == ("native" if cpu else "mjx")


def test_code_digest_covers_the_native_engine(tmp_path):
    """A changed plugin source (or any engine module) makes a resume refuse; a changed docstring does not."""
    import shutil

    from coexos_id.sweep import files
    pkg = tmp_path / "coexos_id"
    shutil.copytree(ROOT / "coexos_id", pkg, ignore=shutil.ignore_patterns("*.so", "__pycache__"))
    shutil.copytree(ROOT / "models", tmp_path / "models")
    assert files.code_digest(pkg) == files.code_digest()
    c = pkg / "physics" / "native" / "coexos_plugin.c"
    c.write_text(c.read_text() + "\n/* an edit */\n")
    assert files.code_digest(pkg) != files.code_digest()
    shutil.copy(ROOT / "coexos_id" / "physics" / "native" / "coexos_plugin.c", c)
    for name in ("physics/backend.py", "physics/native/engine.py", "sweep/native.py"):
        f = pkg / name
        text = f.read_text()
        f.write_text(text.replace('"""', '"""Edited. ', 1))
        assert files.code_digest(pkg) == files.code_digest(), name          # a docstring only
        f.write_text(text + "\nEDITED = 1\n")
        assert files.code_digest(pkg) != files.code_digest(), name
        f.write_text(text)


@pytest.mark.parametrize("backend", ["native", "mjx"])
def test_chunk_too_large_for_memory_is_refused_before_compute(tmp_path, backend):
    cfg = small_problem_config("chunk_size = 100000\nmemory_limit_gb = 1.0", backend)
    with pytest.raises(sc.SweepConfigError) as e:
        sweep.run_sweep(cfg, tmp_path / "out")
    msg = str(e.value)
    assert "run.chunk_size = 100000" in msg and "use at most" in msg, msg
    assert not (tmp_path / "out").exists()          # nothing written, nothing run
    # the largest chunk the message allows does fit
    allowed = int(msg.split("use at most ")[1].split()[0])
    inputs = plan.build_inputs(cfg)
    pl = plan.plan_chunks(inputs, 8, jax.devices(), allowed)
    assert pl.per_device * pl.bytes_per_sample <= pl.usable_bytes_per_device


@pytest.mark.parametrize("backend", ["native", "mjx"])
def test_one_sample_too_large_is_refused(tmp_path, backend):
    cfg = small_problem_config("memory_limit_gb = 1e-6", backend)
    with pytest.raises(sc.SweepConfigError, match="one sample needs about"):
        sweep.run_sweep(cfg, tmp_path / "out")


@pytest.mark.parametrize("backend", ["native", "mjx"])
def test_auto_chunks_fit_memory_and_balance_padding(backend):
    cfg = small_problem_config("memory_limit_gb = 0.05\nmax_chunk_size = 100000", backend)
    inputs = plan.build_inputs(cfg)
    devices = jax.devices() * 4        # planning only: four "devices" of this memory (MJX; native: threads)
    pl = plan.plan_chunks(inputs, 1000, devices)
    assert pl.per_device * pl.bytes_per_sample <= pl.usable_bytes_per_device
    assert pl.n_devices == (1 if backend == "native" else 4)
    assert pl.chunk_size % pl.n_devices == 0 and pl.n_chunks * pl.chunk_size - 1000 < pl.chunk_size
    # the full protocol needs more per sample than a trimmed one: the trajectory dominates
    full = plan.bytes_per_sample(inputs)
    short = plan.bytes_per_sample(plan.build_inputs(parse(GOOD.replace(
        'name = "I"', 'name = "I"\nseconds = 5.0\nphi_start_deg = 5.0\nphi_peak_deg = 20.0\nsettle_s = 0.1')
        .replace("x64 = true", f'x64 = true\nbackend = "{backend}"'))))
    assert full > 2 * short


def test_native_default_chunks_are_a_few_samples_per_thread():
    from coexos_id.physics import backend
    inputs = plan.build_inputs(small_problem_config("", "native"))
    pl = plan.plan_chunks(inputs, 100_000, jax.devices())
    threads = backend.default_threads(1 << 30)
    assert pl.n_devices == 1 and pl.chunk_size <= plan.NATIVE_CHUNK_PER_THREAD * threads
    assert pl.n_chunks * pl.chunk_size - 100_000 < pl.chunk_size


def test_cli_reports_config_errors_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("[50.0, 500.0]", "[500.0, 50.0]"))
    assert cli.main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lo = 500 > hi = 50" in err[0] and "range" in err[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("backend", ["native", "mjx"])
def test_cli_check_prints_the_plan_and_computes_nothing(tmp_path, capsys, backend):
    good = tmp_path / "good.toml"
    good.write_text(GOOD.replace("x64 = true", f'x64 = true\nbackend = "{backend}"'))
    assert cli.main(["sweep", str(good), "--out", str(tmp_path / "o"), "--check"]) == 0
    out = capsys.readouterr().out
    where = "the native engine (" if backend == "native" else "1 device(s)"
    assert "8 samples x 1 experiment(s)" in out and f"1 chunk(s) of 8 samples on {where}" in out, out
    assert not (tmp_path / "o").exists()


def test_cli_devices_apply_to_mjx_only(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text(GOOD.replace("x64 = true", 'x64 = true\nbackend = "native"'))
    assert cli.main(["sweep", str(good), "--out", str(tmp_path / "o"), "--devices", "1", "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--devices" in err[0] and 'backend = "mjx"' in err[0], err


# ---------------------------------------------------------------------------
# Designs

def grid_cfg():
    return parse(GOOD.replace('design = "lhs"\nn_samples = 8', 'design = "grid"')
                 .replace('unit = "N/m" }', 'unit = "N/m", steps = 4, scale = "log" }')
                 .replace('"arm.upper_arm_mass_kg" = { range = [1.0, 4.0], unit = "kg" }',
                          '"arm.upper_arm_mass_kg" = { values = [1.0, 2.5, 4.0], unit = "kg" }'))


def test_grid_is_full_factorial_with_log_spacing():
    x = design.design(grid_cfg())
    assert x.shape == (12, 2)
    k = np.unique(x[:, 0])
    np.testing.assert_allclose(k, 50.0 * 10.0 ** (np.arange(4) / 3))      # geometric: 50 .. 500
    assert {tuple(r) for r in x} == {(a, b) for a in k for b in (1.0, 2.5, 4.0)}


def test_lhs_hits_every_stratum_once_and_is_reproducible():
    cfg = parse(GOOD.replace("n_samples = 8", "n_samples = 50"))
    x = design.design(cfg)
    for j, (lo, hi) in enumerate([(50.0, 500.0), (1.0, 4.0)]):
        strata = np.floor((x[:, j] - lo) / (hi - lo) * 50).astype(int)
        assert sorted(strata) == list(range(50))
    np.testing.assert_array_equal(x, design.design(cfg))
    other = design.design(parse(GOOD.replace("n_samples = 8", "n_samples = 50").replace("seed = 3", "seed = 4")))
    assert not np.allclose(x, other)


def test_sobol_is_balanced_and_lists_are_crossed():
    text = GOOD.replace('design = "lhs"', 'design = "sobol"').replace("n_samples = 8", "n_samples = 64")
    text = text.replace('"arm.upper_arm_mass_kg" = { range = [1.0, 4.0], unit = "kg" }',
                        '"arm.upper_arm_mass_kg" = { range = [1.0, 4.0], unit = "kg" }\n'
                        '"geometry.d0_m" = { values = [0.02, 0.04], unit = "m" }')
    x = design.design(parse(text))
    assert x.shape == (128, 3)
    a, b = x[x[:, 2] == 0.02], x[x[:, 2] == 0.04]
    np.testing.assert_array_equal(a[:, :2], b[:, :2])       # each listed value gets the whole design
    u = (a[:, 0] - 50.0) / 450.0
    # a scrambled Sobol' set of 2^6 points has exactly 8 points in each 1/8 of every axis
    assert np.all(np.bincount(np.floor(u * 8).astype(int), minlength=8) == 8)


# ---------------------------------------------------------------------------
# Metric maths

def test_loop_area_of_an_ellipse_and_its_orientation():
    t = np.linspace(0, 2 * np.pi, 2001)
    x, y = 0.3 * np.cos(t), 0.02 * np.sin(t)
    mask = np.ones_like(t, bool)
    area = float(sm.loop_area(jnp.asarray(x), jnp.asarray(y), jnp.asarray(mask)))
    assert area == pytest.approx(np.pi * 0.3 * 0.02, rel=1e-5)
    assert float(sm.loop_area(jnp.asarray(x[::-1]), jnp.asarray(y[::-1]), jnp.asarray(mask))) == pytest.approx(-area)
    # samples outside the mask (garbage) do not count
    xg = np.concatenate([[9.0, -9.0], x, [5.0]])
    yg = np.concatenate([[4.0, 1.0], y, [-3.0]])
    mg = np.concatenate([[False, False], mask, [False]])
    assert float(sm.loop_area(jnp.asarray(xg), jnp.asarray(yg), jnp.asarray(mg))) == pytest.approx(area, rel=1e-9)


def test_loop_area_is_positive_when_the_descent_lags_above_the_ascent():
    phi = np.concatenate([np.linspace(0.8, 2.1, 50), np.linspace(2.1, 0.8, 50)])
    d3 = np.concatenate([np.zeros(50), np.full(50, 0.01)])        # 10 mm higher on the way down
    d3[50] = 0.0                                                     # the turn at the peak
    area = float(sm.loop_area(jnp.asarray(phi), jnp.asarray(d3), jnp.ones(100, bool)))
    assert area == pytest.approx(0.01 * 1.3, rel=0.03)


def test_masked_reductions():
    t = np.arange(400) / 400
    x = np.stack([3.0 * np.sin(2 * np.pi * 4 * t), np.full(400, -2.0)], axis=1)
    mask = t < 0.5                               # two full periods
    np.testing.assert_allclose(sm.masked_rms(jnp.asarray(x), jnp.asarray(mask)), [3 / np.sqrt(2), 2.0], rtol=1e-9)
    x[~mask] = 100.0
    np.testing.assert_allclose(sm.masked_max(jnp.asarray(np.abs(x)), jnp.asarray(mask)), [3.0, 2.0], atol=1e-3)
    np.testing.assert_allclose(sm.range_excess(jnp.array([[-0.01, 0.05, 0.13]]), jnp.zeros(3), jnp.full(3, 0.12)),
                               [[0.01, 0.0, 0.01]], atol=1e-15)


@pytest.mark.parametrize("xp", [jnp, np], ids=["jax", "numpy"])
def test_trial_metrics_on_a_synthetic_trajectory(xp):
    """The same functions on JAX arrays (the MJX program) and NumPy arrays (the native backend)."""
    T, nq = 20, 8
    lay = sm.MetricLayout(slider_qpos=(0, 1, 2, 3), active_qpos=(4, 5, 6, 7, 0), passive_qpos=(0, 1, 2, 3, 4, 5),
                          passive_lo=(-0.05,) * 4 + (-1.0,) * 2, passive_hi=(0.05, 0.05, 0.12, 0.1, 1.0, 1.0),
                          log_dt=0.01, groups=sc.METRIC_GROUPS)
    qpos = np.zeros((T, nq))
    qpos[:, 2] = np.linspace(0.0, 0.15, T)       # d3 ramps past P3's 0.12 m stop
    qpos[3, 0] = 0.5                             # outside the window: ignored
    torque = np.zeros((T, 5))
    torque[:, 1] = 2.0
    force = np.zeros((T, 2, 3))
    force[:, 0, :] = [3.0, 0.0, 4.0]
    traj = Trajectory(xp.arange(T) * 0.01, xp.asarray(qpos), xp.zeros((T, nq)), xp.zeros((T, 5)),
                      xp.asarray(torque), xp.asarray(force))
    phase = np.where(np.arange(T) < 5, 2, 3)
    valid = np.arange(T) < 18                    # the last two samples are padding
    out = sm.trial_metrics(traj, xp.asarray(phase), xp.asarray(valid), xp.asarray([3, 4, 5]), lay)
    assert isinstance(out, np.ndarray) == (xp is np)          # NumPy in, NumPy out: no JAX call
    out = np.asarray(out)
    m = dict(zip(sm.metric_names(sc.METRIC_GROUPS), out))
    assert m["d1_max_m"] == 0.0 and m["d3_max_m"] == pytest.approx(0.15 * 17 / 19)
    assert m["torque_R2_peak_nm"] == m["torque_R2_rms_nm"] == 2.0 and m["torque_R1_rms_nm"] == 0.0
    assert m["force_upper_arm_peak_n"] == pytest.approx(5.0) and m["force_forearm_peak_n"] == 0.0
    assert m["range_excess_P3_m"] == pytest.approx(0.15 * 17 / 19 - 0.12)
    n_over = int(np.sum(valid & (phase == 3) & (qpos[:, 2] > 0.12)))
    assert m["range_violation_time_s"] == pytest.approx(0.01 * n_over) and n_over > 0
    assert m["diverged"] == 0.0
    rec = sm.trajectory_record(traj, lay, 2)
    assert rec["d_m"].shape == (10, 4) and isinstance(rec["d_m"], np.ndarray) == (xp is np)
    qpos[10, 1] = np.nan
    traj = Trajectory(traj.time_s, xp.asarray(qpos), traj.qvel, traj.q_ref, traj.torque_sensor_nm, traj.tissue_force_n)
    out = np.asarray(sm.trial_metrics(traj, xp.asarray(phase), xp.asarray(valid), xp.asarray([3, 4, 5]), lay))
    assert out[-1] == 1.0 and np.isnan(out[:-1]).all()


def test_metric_names_carry_units():
    for n in sm.metric_names(sc.METRIC_GROUPS):
        assert n == "diverged" or n.endswith(("_m", "_nm", "_n", "_rad", "_s", "_m_rad")), n
    assert {f"range_excess_{j}_{'m' if j in names.SLIDERS else 'rad'}" for j in names.PASSIVE_JOINTS} <= set(
        sm.metric_names(["range"]))


def test_native_param_setter_is_with_values():
    """The native executor's fast per-sample parameter sets equal ``params.with_values`` for every kind of
    entry (scalars, per-joint vectors, the hysteresis bank's 2-D array, a parameter file's base)."""
    from coexos_id.model import params
    from coexos_id.sweep import native
    base = params.from_flat({"sliders.P1.coulomb_n": 5.0})
    every = params.flat_names(base)
    names = ("drives.R2.balance_r2_nm", "tissue.forearm.hysteresis_1000um_n_per_m", "arm.upper_arm_mass_kg",
             "sliders.P3.stiffness_n_per_m", "drives.R4.coulomb_nm")
    assert set(names) <= set(every)
    setter = native.param_setter(base, names)
    for k in range(3):
        v = 1.0 + np.arange(len(names)) + 10.0 * k
        got, want = setter(v), params.with_values(base, names, v, xp=np)
        assert params.to_flat(got) == params.to_flat(want)
        assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(got))
    assert params.to_flat(base)["sliders.P1.coulomb_n"] == 5.0                 # the base is not written
