"""Sweeps end to end: physics in the table, MJX sharded == native, kill + resume, plots.

The reference run, the kill and resume and the finished-sweep checks run on the native backend
(the default on a CPU: nothing compiles).  MJX is compiled once, for the one test whose subject
it is: the four-device run (``--xla_force_host_platform_device_count=4`` must be set before JAX
starts, so it runs in a subprocess, started first so it compiles while the rest runs), whose
sharded, padded chunks must give the native results: the two engines agree to about 3e-11 of each
value in float64 (measured on the tiny sweep), held here to 1e-9.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from scipy.stats import spearmanr

from coexos_id.cli import main as cli
from coexos_id.sweep import files
from coexos_id.sweep import run as sweep
from coexos_id.sweep.config import SweepConfigError, load_config
from coexos_id.sweep.design import design
from coexos_id.sweep.metrics import metric_names

ROOT = Path(__file__).resolve().parent.parent
CACHE = os.environ.get("COEXOS_JAX_CACHE", str(ROOT / ".jax_cache"))

# The smallest sweep (two 0.34 s trials, 6 samples), shared with notebooks/03; run.backend = auto (native).
CONFIG = (ROOT / "fit" / "sweeps" / "tiny.toml").read_text()
MJX_CONFIG = CONFIG.replace("[run]\n", '[run]\nbackend = "mjx"\n')

# The killed run: the process dies by SIGKILL right after chunk 0's files are in place, while
# chunk 1 is already running on the device.
KILLER = textwrap.dedent("""
    import os, signal, sys
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)
    from coexos_id.sweep import config, run
    cfg = config.load_config(sys.argv[1])
    run.run_sweep(cfg, sys.argv[2], progress=False,
                    on_chunk=lambda k: os.kill(os.getpid(), signal.SIGKILL))
""")


def _env(**extra) -> dict:
    env = dict(os.environ, COEXOS_JAX_CACHE=CACHE, PYTHONPATH=str(ROOT))
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sweep")
    (d / "tiny.toml").write_text(CONFIG)
    (d / "tiny_mjx.toml").write_text(MJX_CONFIG)
    return d


@pytest.fixture(scope="module")
def sharded_proc(workdir):
    """The CLI on four CPU devices with MJX, chunks of 4 (the last one padded), started first: it compiles
    while the native runs go on."""
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    proc = subprocess.Popen([sys.executable, "-m", "coexos_id.cli", "sweep", str(workdir / "tiny_mjx.toml"),
                             "--out", str(workdir / "four"), "--chunk-size", "4"],
                            env=_env(XLA_FLAGS=flags), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def run_and_kill(workdir, sharded_proc):
    """In-process native run, then the killed native run started in the background (while the
    four-device MJX run is still going)."""
    cfg = load_config(workdir / "tiny.toml")
    log = io.StringIO()
    res = sweep.run_sweep(cfg, workdir / "one", stream=log)
    (workdir / "one.log").write_text(log.getvalue())
    table, meta = files.read_results(workdir / "one")
    killed = subprocess.Popen([sys.executable, "-c", KILLER, str(workdir / "tiny.toml"), str(workdir / "killed")],
                              env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield (res, {c: table.column(c).to_numpy() for c in table.column_names}, meta), killed
    if killed.poll() is None:
        killed.kill()
        killed.wait()


@pytest.fixture(scope="module")
def reference(run_and_kill):
    """(result, table columns, table metadata) of the native run."""
    return run_and_kill[0]


def test_progress_is_logged_per_chunk_when_not_on_a_terminal(reference, workdir):
    lines = (workdir / "one.log").read_text().splitlines()
    assert len(lines) == 3 and all("samples/s" in ln and "steps/s" in ln for ln in lines)
    assert lines[-1].startswith("sweep: chunk 3/3 done, 6/6 samples")


def test_table_has_one_row_per_sample_with_units_and_physics(reference, workdir):
    res, cols, meta = reference
    assert res.computed_chunks == (0, 1, 2) and res.plan.chunk_size == 2
    np.testing.assert_array_equal(cols["sample"], np.arange(6))
    cfg = load_config(workdir / "tiny.toml")
    np.testing.assert_array_equal(cols["arm.upper_arm_mass_kg"], design(cfg)[:, 0])
    assert list(cols) == files.columns_of(cfg)
    assert meta["units"]["I.force_upper_arm_peak_n"] == "N" and meta["units"]["sliders.P3.stiffness_n_per_m"] == "N/m"
    for lab in ("I", "III"):
        assert not cols[f"{lab}.diverged"].any()
        assert all(np.isfinite(cols[f"{lab}.{m}"]).all() for m in metric_names(cfg.metrics) if m != "diverged")
    mass = cols["arm.upper_arm_mass_kg"]
    # The upper-arm strap carries the arm: a heavier arm loads it more and R2 lifts more.
    assert spearmanr(mass, cols["I.force_upper_arm_peak_n"]).statistic == pytest.approx(1.0)
    assert spearmanr(mass, cols["I.torque_R2_peak_nm"]).statistic == pytest.approx(1.0)
    # Experiment I straps the upper arm only; III straps both cuffs.
    assert np.all(cols["I.force_forearm_peak_n"] == 0.0) and np.all(cols["III.force_forearm_peak_n"] > 1.0)
    # P1/P2 are locked in Experiment I: they barely move (lock spring 1e5 N/m), unlike III's released ones.
    assert np.abs(cols["I.d1_max_m"]).max() < 1e-4 < np.abs(cols["III.d2_max_m"]).min()


def test_trajectories_agree_with_the_metrics(reference, workdir):
    _, cols, _ = reference
    g = zarr.open_group(str(workdir / "one" / "trajectories.zarr"), mode="r")
    d, phase, valid = g["d_m"][:], g["phase"][:], g["valid"][:]
    assert d.shape[:2] == (6, 2) and np.isfinite(d).all()
    for e, lab in enumerate(("I", "III")):
        win = valid[e] & np.isin(phase[e], [3, 4, 5])
        np.testing.assert_allclose(d[:, e, win, 2].max(axis=1), cols[f"{lab}.d3_max_m"], rtol=0, atol=1e-15)
        tau = g["torque_nm"][:, e][:, win, 1]
        np.testing.assert_allclose(np.sqrt(np.mean(tau**2, axis=1)), cols[f"{lab}.torque_R2_rms_nm"], rtol=1e-12)
    assert valid[1].sum() == 25 < valid[0].sum()          # III cut at 0.25 s, padded to I's length


def test_mjx_on_four_devices_gives_the_native_results(reference, sharded_proc, workdir):
    """The MJX program sharded over four devices (padded last chunk) against the native engine: the same
    table and trajectories (rtol 1e-9; measured 3e-11 at worst, in small reaction torques)."""
    out, _ = sharded_proc.communicate(timeout=600)
    assert sharded_proc.returncode == 0, out
    assert "4 device(s)" in out and "computed 2 chunk(s)" in out
    _, cols, meta_native = reference
    table, meta = files.read_results(workdir / "four")
    assert meta["chunk_size"] == 4 and meta["backend"] == "mjx" and meta_native["backend"] == "native"
    assert meta["digest"] == meta_native["digest"] and table.column_names == list(cols)
    for c, ref in cols.items():
        got = table.column(c).to_numpy()
        if ref.dtype == bool or c == "sample" or c in meta["parameters"]:
            np.testing.assert_array_equal(got, ref, err_msg=c)
        else:
            np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-15, err_msg=c)
    g1 = zarr.open_group(str(workdir / "one" / "trajectories.zarr"), mode="r")
    g4 = zarr.open_group(str(workdir / "four" / "trajectories.zarr"), mode="r")
    valid = g1["valid"][:]
    np.testing.assert_array_equal(valid, g4["valid"][:])
    for name in ("d_m", "angle_rad", "torque_nm", "tissue_force_n"):
        for e in range(valid.shape[0]):          # beyond an experiment's horizon the engines pad differently
            a, b = g1[name][:, e][:, valid[e]], g4[name][:, e][:, valid[e]]
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.abs(b).max(), err_msg=name)


def test_a_killed_sweep_resumes_without_recomputing(run_and_kill, workdir):
    (_, ref_cols, _), proc = run_and_kill
    out = workdir / "killed"
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == -signal.SIGKILL, log
    parts = sorted(p.name for p in (out / files.PARTS).iterdir())
    assert parts == ["chunk-000000.parquet"]                   # whole, and nothing else
    assert not (out / files.RESULTS).exists()
    first = pq.read_table(out / files.PARTS / parts[0])
    with pytest.raises(FileExistsError, match="--resume"):
        sweep.run_sweep(load_config(workdir / "tiny.toml"), out, progress=False)

    seen = []
    res = sweep.run_sweep(load_config(workdir / "tiny.toml"), out, mode="resume", progress=False,
                          on_chunk=seen.append)
    assert res.skipped_chunks == (0,) and res.computed_chunks == (1, 2) and seen == [1, 2]
    table, _ = files.read_results(out)
    assert table.slice(0, 2).select(first.column_names).equals(first.replace_schema_metadata(None))
    for c, ref in ref_cols.items():
        np.testing.assert_array_equal(table.column(c).to_numpy(), ref, err_msg=c)     # identical
    assert not (out / files.PARTS).exists()


def test_finished_sweep_resume_is_a_no_op_and_changed_config_is_refused(reference, workdir, tmp_path):
    res = sweep.run_sweep(load_config(workdir / "tiny.toml"), workdir / "one", mode="resume")
    assert res.computed_chunks == () and res.skipped_chunks == (0, 1, 2)
    changed = tmp_path / "changed.toml"
    changed.write_text(CONFIG.replace("[50.0, 500.0]", "[60.0, 500.0]"))
    with pytest.raises(SweepConfigError, match="not the configuration this sweep was started with"):
        sweep.run_sweep(load_config(changed), workdir / "one", mode="resume")


def test_resume_refuses_another_backend(tmp_path):
    """The engines agree only to rounding: a sweep started on one is not finished on the other."""
    (tmp_path / "mjx.toml").write_text(MJX_CONFIG)

    def interrupt(k):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(load_config(ROOT / "fit" / "sweeps" / "tiny.toml"), tmp_path / "s", progress=False,
                        on_chunk=interrupt)
    assert json.loads((tmp_path / "s" / files.MANIFEST).read_text())["backend"] == "native"
    with pytest.raises(SweepConfigError, match=r'\[run\] backend: .* started on the native backend .* '
                                               r'backend = "native"'):
        sweep.run_sweep(load_config(tmp_path / "mjx.toml"), tmp_path / "s", mode="resume", progress=False)


def test_resume_refuses_changed_base_parameters(reference, tmp_path):
    from coexos_id.model import paramfile, params
    base = paramfile.save(params.default_params(), tmp_path / "base.json")
    cfg_file = tmp_path / "based.toml"
    cfg_file.write_text(CONFIG.replace('seed = 3', 'seed = 3\nbase_params = "base.json"'))

    def interrupt(k):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(load_config(cfg_file), tmp_path / "s", progress=False, on_chunk=interrupt)
    assert [p.name for p in (tmp_path / "s" / files.PARTS).iterdir()] == ["chunk-000000.parquet"]
    p = params.from_flat({"sliders.P1.coulomb_n": 5.0}, paramfile.load(base))
    paramfile.save(p, base, overwrite=True)
    with pytest.raises(SweepConfigError, match="base parameters"):
        sweep.run_sweep(load_config(cfg_file), tmp_path / "s", mode="resume", progress=False)


def test_plot_sweep_writes_sensitivities(reference, workdir, capsys):
    plots = workdir / "plots"
    assert cli.main(["plot-sweep", str(workdir / "one"), "--out", str(plots),
                     "--metrics", "I.force_upper_arm_peak_n", "I.d3_max_m", "III.torque_R2_rms_nm"]) == 0
    names = sorted(p.name for p in plots.iterdir())
    assert {"sensitivity.csv", "sensitivity.png", "scatter.png", "heatmap_I_force_upper_arm_peak_n.png"} <= set(names)
    rows = {r.split(",")[0]: r.split(",")[1:] for r in (plots / "sensitivity.csv").read_text().splitlines()}
    assert rows["metric"] == ["arm.upper_arm_mass_kg", "sliders.P3.stiffness_n_per_m"]
    assert float(rows["I.force_upper_arm_peak_n"][0]) == pytest.approx(1.0)
    assert cli.main(["plot-sweep", str(workdir / "one"), "--out", str(plots)]) == 2        # no overwrite
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize("mode", ["--overwrite", "--resume", None])
def test_a_folder_that_is_not_a_sweep_is_never_cleared(tmp_path, capsys, mode):
    """`sweep CONFIG --out <a dataset>`: refused in every mode; the dataset's manifest.json survives."""
    ds = tmp_path / "ds"
    (ds / "trials").mkdir(parents=True)
    manifest = json.dumps({"format": "coexos-id/dataset", "version": 1, "participants": [], "trials": []})
    (ds / "manifest.json").write_text(manifest)
    (ds / "trials" / "t.parquet").write_bytes(b"PAR1")
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(CONFIG)
    before = sorted(p.relative_to(ds) for p in ds.rglob("*"))
    assert cli.main(["sweep", str(cfg), "--out", str(ds)] + ([mode] if mode else [])) == 2
    err = capsys.readouterr().err
    assert "not a sweep's folder" in err and "manifest.json" in err and "Traceback" not in err
    assert (ds / "manifest.json").read_text() == manifest
    assert sorted(p.relative_to(ds) for p in ds.rglob("*")) == before
    with pytest.raises(SweepConfigError, match="nothing was removed"):
        files.clear(ds)
    assert (ds / "manifest.json").read_text() == manifest


def test_a_sweep_folder_is_recognised_by_its_manifest(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    assert files.foreign_contents(out) == [] and not files.is_sweep(out)
    (out / ".manifest.json.abc.tmp").write_text("{")            # what a kill leaves
    assert files.foreign_contents(out) == []
    (out / "manifest.json").write_text(json.dumps({"format": files.FORMAT}))
    (out / "results.parquet").write_bytes(b"")
    assert files.is_sweep(out) and files.foreign_contents(out) == []
    files.clear(out)
    assert not (out / "manifest.json").exists() and not (out / "results.parquet").exists()
