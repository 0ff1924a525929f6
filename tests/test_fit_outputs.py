"""The fit's results folder and report, on a hand-made result (no optimisation runs here).

``fit --out`` at a regular file or at a folder that is not a fit's is refused before anything runs;
``--overwrite`` replaces only what the earlier fit's manifest lists and removes what this fit did not
write again (a participant or a trial fewer), never a file the fit did not write.  The report names its
inputs, versions, date and how the optimisation ended; its figures have whole-iteration ticks, short
correlation labels and the residuals of each unit on their own axes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from coexos_id import fileio
from coexos_id.cli import main as cli
from coexos_id.identify import report, results
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.prepare import RawTrial
from coexos_id.identify.residuals import CHANNELS_D, CHANNELS_T, FitLayout
from coexos_id.model import params

ROOT = Path(__file__).resolve().parent.parent
DEVICE = ("sliders.P3.stiffness_n_per_m", "drives.R2.balance_r2_nm")
PARTICIPANT = ("tissue.upper_arm.elastic_n_per_m", "shoulder.l0_m")


def fake_result(pids=("p01", "p02"), m=40, converged=False) -> results.FitResult:
    """A result of the fit's shape: one trial per participant, a channel delay per trial."""
    base = params.default_params()
    flat = params.to_flat(base)
    tids = tuple(f"T_{p}" for p in pids)
    lay = FitLayout(DEVICE, PARTICIPANT, tuple(pids), ("offset.draw_wire_s",), tids, tuple(pids))
    x = np.array([flat[n] for n in DEVICE] + [flat[n] for _ in pids for n in PARTICIPANT] + [0.01] * len(pids))
    rng = np.random.default_rng(0)
    trials = []
    for tid, pid in zip(tids, pids):
        t = np.arange(m) * 0.01
        cols = {"time_s": t, "angle_R2_rad": np.linspace(0.2, 1.5, m)}
        cols.update({c: 0.01 + 1e-3 * np.sin(t) for c in CHANNELS_D})
        cols.update({c: np.cos(t) for c in CHANNELS_T})
        trials.append(RawTrial(tid, pid, cols, np.zeros(6), np.ones(2), "I"))
    n = lay.size
    corr = np.eye(n) + 0.3 * (1 - np.eye(n))
    return results.FitResult(
        layout=lay, u=np.zeros(n), x=x, ci95=(x * 0.9, x * 1.1), cov_u=np.eye(n), correlation=corr,
        cost_history=[10.0, 5.0, 4.7], iterations=2, converged=converged,
        residual_rms={"d3_mm": 0.5, "T2_nm": 0.3}, identifiability=[], singular_values=np.ones(n),
        wall_time_s=1.0, params_by_participant={p: base for p in pids},
        residuals_by_trial=rng.normal(size=(len(pids), m * 8)), trials=trials)


@pytest.fixture
def quick_figures(monkeypatch):
    """The report's PNGs as placeholders (the tests of the folder need their names, not their pixels)."""
    import matplotlib.pyplot as plt

    def save(fig, path):
        plt.close(fig)
        Path(path).write_bytes(b"png")
    monkeypatch.setattr(report, "_save", save)


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_new_folder_gets_the_results_and_a_manifest_of_them(tmp_path):
    out = tmp_path / "fit"
    res = fake_result()
    paths = results.write_results(res, FitConfig(), out, inputs={"dataset": "/data/ds", "recipe": "fit/x.toml"})
    man = json.loads((out / "manifest.json").read_text())
    assert man["format"] == results.FIT_FORMAT and man["inputs"] == {"dataset": "/data/ds", "recipe": "fit/x.toml"}
    assert set(man["files"]) == set(fileio.files_under(out)) - {"manifest.json"}
    assert {"params.json", "participants/p02.json", "report/loop_01.png", "fitted_scene.xml"} <= set(man["files"])
    assert man["versions"]["numpy"] == np.__version__ and man["date"].endswith("+00:00")
    assert paths["report"] == out / "report" / "report.html"
    with pytest.raises(FileExistsError, match="params.json exists; pass --overwrite"):
        results.write_results(res, FitConfig(), out)


def test_overwrite_removes_only_what_the_earlier_fit_wrote(tmp_path, quick_figures):
    out = tmp_path / "fit"
    results.write_results(fake_result(("p01", "p02", "p03")), FitConfig(), out)
    (out / "notes.txt").write_text("mine")
    (out / "participants" / "mine.json").write_text("{}")
    (out / "report" / "extra.png").write_bytes(b"png")
    results.write_results(fake_result(("p01",)), FitConfig(), out, overwrite=True)
    left = set(fileio.files_under(out))
    assert not any(f in left for f in ("participants/p02.json", "participants/p03.json", "report/trial_01.png",
                                       "report/loop_02.png"))
    assert {"notes.txt", "participants/mine.json", "report/extra.png", "participants/p01.json"} <= left
    assert "participants/p02.json" not in json.loads((out / "manifest.json").read_text())["files"]


def test_a_manifest_never_removes_a_file_outside_its_folder(tmp_path, quick_figures):
    out = tmp_path / "fit"
    results.write_results(fake_result(), FitConfig(), out)
    outside = tmp_path / "outside.txt"
    outside.write_text("keep")
    doc = json.loads((out / "manifest.json").read_text())
    doc["files"] += ["../outside.txt", str(outside)]
    (out / "manifest.json").write_text(json.dumps(doc))
    results.write_results(fake_result(), FitConfig(), out, overwrite=True)
    assert outside.read_text() == "keep"


@pytest.mark.parametrize("kind", ["unrelated", "dataset", "params-file", "file"])
def test_a_place_that_is_not_a_fits_is_refused_and_left_alone(tmp_path, kind):
    out = tmp_path / "out"
    if kind == "file":
        out.write_text("a file")
    else:
        out.mkdir()
        if kind == "unrelated":
            (out / "thesis.tex").write_text("x")
            (out / "figures").mkdir()
        elif kind == "dataset":
            (out / "manifest.json").write_text(json.dumps({"format": "coexos-id/dataset", "trials": []}))
        else:
            (out / "params.json").write_text(json.dumps({"format": params.FORMAT, "parameters": {}}))
    before = snapshot(out) if out.is_dir() else out.read_bytes()
    for overwrite in (False, True):
        with pytest.raises(FitError, match="is a file, not a folder" if kind == "file" else
                           "not a fit's results folder .* choose a new or empty folder"):
            results.write_results(fake_result(), FitConfig(), out, overwrite=overwrite)
    assert (snapshot(out) if out.is_dir() else out.read_bytes()) == before


def test_an_earlier_versions_fit_folder_and_a_killed_fit_are_recognised(tmp_path, quick_figures):
    out = tmp_path / "fit"
    results.write_results(fake_result(("p01", "p02")), FitConfig(), out)
    (out / "manifest.json").unlink()              # as a fit before the manifest left it
    assert "participants/p02.json" in results.fit_files(out)
    results.write_results(fake_result(("p01",)), FitConfig(), out, overwrite=True)
    assert not (out / "participants" / "p02.json").exists()
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "checkpoint.json").write_text(json.dumps({"labels": [], "u": []}))
    (killed / ".checkpoint.json.abc123.tmp").write_text("{")
    assert results.fit_files(killed) == ["checkpoint.json"]
    with pytest.raises(FileExistsError, match="unfinished fit .* --resume"):
        results.check_out_dir(killed)
    assert results.check_out_dir(killed, resume=True) == ["checkpoint.json"]
    results.write_results(fake_result(), FitConfig(), killed)      # the fit that wrote the checkpoint
    (out / "manifest.json").unlink()
    (out / "notes.txt").write_text("mine")        # no manifest and a file no fit writes: not the fit's
    with pytest.raises(FitError, match="notes.txt"):
        results.check_out_dir(out, overwrite=True)


def test_cli_refuses_out_before_the_fit_runs(tmp_path, capsys):
    ds = ROOT / "datasets" / "examples"
    unrelated = tmp_path / "docs"
    unrelated.mkdir()
    (unrelated / "a.txt").write_text("x")
    a_file = tmp_path / "f.txt"
    a_file.write_text("x")
    for out, words in ((unrelated, "not a fit's results folder (it holds a.txt"), (a_file, "is a file")):
        for extra in ([], ["--overwrite"]):
            assert cli.main(["fit", str(ds), "--out", str(out), *extra]) == 2
            err = capsys.readouterr().err.strip()
            assert err.startswith("coexos-id fit: error: ") and words in err and str(out) in err
    assert (unrelated / "a.txt").read_text() == "x" and a_file.read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["docs", "f.txt"]
    with pytest.raises(SystemExit):
        cli.main(["fit", str(ds), "--out", str(tmp_path / "n"), "--max-iterations", "-1"])
    assert "--max-iterations" in capsys.readouterr().err


def test_fit_check_sets_the_problem_up_and_runs_nothing(tmp_path, capsys):
    """``fit --check``: the dataset, recipe and prior read and the problem set up (every recipe check), a
    summary of what would be fitted, nothing simulated or written; a recipe without its [fit] table (an
    empty or cut file) is refused rather than run at the built-in defaults."""
    ds, bundled = ROOT / "datasets" / "bundled" / "dataset", ROOT / "datasets" / "bundled"
    before = sorted(p.name for p in tmp_path.iterdir())
    assert cli.main(["fit", str(ds), "--config", str(ROOT / "fit" / "demo.toml"), "--prior",
                     str(bundled / "bench_calibration.json"), "--participant", "P01", "--check"]) == 0
    out = capsys.readouterr().out
    assert "2 unknowns" in out and "tissue.upper_arm.elastic_n_per_m" in out and "nothing was run" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    empty = tmp_path / "empty.toml"
    empty.write_text("# only a comment: the rest of the file was lost\n")
    assert cli.main(["fit", str(ds), "--config", str(empty), "--check"]) == 2
    assert "no [fit] table" in capsys.readouterr().err
    assert cli.main(["fit", str(ds)]) == 2
    assert "--out DIR is required" in capsys.readouterr().err


def test_the_report_names_inputs_versions_date_and_how_it_ended(tmp_path):
    res = fake_result()
    about = report.provenance({"dataset": "/data/cohort", "recipe": "fit/default.toml", "prior": None})
    page = report.write_report(res, FitConfig(), tmp_path / "r", about=about).read_text()
    assert "fit report of cohort" in page and "/data/cohort" in page and "fit/default.toml" in page
    assert "prior" not in about["inputs"] and about["date"][:4].isdigit()
    assert f"numpy {np.__version__}" in page and "Python " in page
    assert "Not converged: the fit stopped at its iteration limit (max_iterations = 15" in page
    assert "--resume" in page and "T_p02" in page and "Recipe settings" in page
    ok = report.convergence_text(fake_result(converged=True), FitConfig())
    assert ok.startswith("Converged after 2 iteration(s)") and "cost 10 -> 4.7" in ok
    bare = report.write_report(res, FitConfig(), tmp_path / "b").read_text()
    assert "dataset</th><td>not recorded" in bare
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == sorted(report.file_names(res))


def test_report_figures_are_readable(tmp_path, monkeypatch):
    figs = {}
    monkeypatch.setattr(report, "_save", lambda fig, path: figs.__setitem__(Path(path).name, fig))
    report.write_report(fake_result(), FitConfig(), tmp_path / "r")
    trace = figs["trace.png"].axes[0]
    ticks = [t for t in trace.get_xticks() if trace.get_xlim()[0] <= t <= trace.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks)
    corr = figs["correlation.png"].axes[0]
    labels = [t.get_text() for t in corr.get_xticklabels()]
    assert labels[:3] == ["P3 stiffness", "R2 balance_r2", "p01: UA elastic"] and "T_p02: delay draw_wire" in labels
    assert all(t.get_rotation() == 60 for t in corr.get_xticklabels())
    loop = figs["loop_00.png"].axes
    assert len(loop) == 3 and "[mm]" in loop[1].get_xlabel() and "[N*m]" in loop[2].get_xlabel()
    assert "[N*m]" not in loop[1].get_xlabel() + loop[1].get_title() and "mm" not in loop[2].get_title()


@pytest.mark.parametrize("label, short", [
    ("sliders.P3.stiffness_n_per_m", "P3 stiffness"), ("drives.R5.armature_kg_m2", "R5 armature"),
    ("p01/tissue.forearm.hysteresis_500um_n_per_m", "p01: FA hyst 500um"), ("p01/shoulder.l0_m", "p01: l0"),
    ("T1/offset.torque_s", "T1: delay torque"), ("drives.R1.viscous_nm_s_per_rad", "R1 viscous")])
def test_short_labels(label, short):
    assert report.short_label(label) == short


def test_cli_resume_refuses_a_damaged_checkpoint(tmp_path, capsys):
    out = tmp_path / "fit"
    fileio.write_manifest(out, results.FIT_FORMAT, ["checkpoint.json"])
    for text, words in (("{", "not a readable fit checkpoint"), ('{"u": []}', "not a fit checkpoint (no history")):
        (out / "checkpoint.json").write_text(text)
        assert cli.main(["fit", str(ROOT / "datasets" / "examples"), "--out", str(out), "--resume"]) == 2
        err = capsys.readouterr().err
        assert words in err and "drop --resume" in err and len(err.strip().splitlines()) == 1


def test_resume_refuses_a_checkpoint_of_another_step_or_a_lambda_that_is_not_positive(tmp_path):
    """A checkpoint records the step it was made at: resumed under a recipe of another step (the cohort recipe
    went from 0.5 to 0.25 ms in session 20) its costs would be another model's.  Its lambda must be a positive
    number.  A checkpoint without a step (made before session 20) resumes as before."""
    from types import SimpleNamespace

    from coexos_id.identify.run import start_or_resume
    pb = SimpleNamespace(layout=SimpleNamespace(labels=lambda: ["a", "b"]), u0=np.zeros(2))
    cfg = FitConfig(timestep_s=0.00025, substeps=40)
    path = tmp_path / "checkpoint.json"
    doc = {"labels": ["a", "b"], "u": [0.1, 0.2], "lambda": 1e-3, "history": [5.0, 4.0], "iteration": 1}
    for extra, words in (({"timestep_s": 0.0005}, "made at a step of 0.0005 s and the recipe simulates at 0.00025 s"),
                         ({"lambda": 0.0}, "lambda = 0.0 is not a positive number"),
                         ({"lambda": None}, "lambda = None is not a positive number")):
        path.write_text(json.dumps({**doc, **extra}))
        with pytest.raises(FitError, match=words):
            start_or_resume(pb, cfg, path, resume=True)
    for extra in ({}, {"timestep_s": 0.00025}):
        path.write_text(json.dumps({**doc, **extra}))
        start = start_or_resume(pb, cfg, path, resume=True)
        assert start.iteration == 1 and list(start.u) == [0.1, 0.2]
