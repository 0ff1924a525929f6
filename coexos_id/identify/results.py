"""What a fit hands back and writes: :class:`FitResult`, params.json and its siblings, and ``--prior`` files.

params.json (:func:`results_document`) is a complete parameter set with 95 % intervals, each
participant's values, the cohort's mean and spread and the diagnostics; :func:`load_prior` reads
the cohort's spread back as the prior of a new-patient fit.

The results folder is the fit's: its ``manifest.json`` (format ``coexos-id/fit``, ``fileio``'s
manifest) lists every file the fit wrote there, with the inputs, versions and date.  A folder that
is no fit's (files and no such manifest) is refused as ``--out`` (:func:`check_out_dir`); writing
again removes only the files the earlier fit listed and this one did not write (a participant or a
trial fewer), never anything else.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np

from coexos_id import fileio
from coexos_id.identify.config import FitConfig, FitError
from coexos_id.identify.prepare import RawTrial
from coexos_id.identify.residuals import OFFSET_NAMES, FitLayout, TrialData, unit_of
from coexos_id.model import paramfile, params, units


@dataclasses.dataclass
class FitResult:
    layout: FitLayout
    u: np.ndarray
    x: np.ndarray
    ci95: tuple[np.ndarray, np.ndarray]
    cov_u: np.ndarray
    correlation: np.ndarray
    cost_history: list[float]
    iterations: int
    converged: bool
    residual_rms: dict[str, float]
    identifiability: list[dict]
    singular_values: np.ndarray
    wall_time_s: float
    params_by_participant: dict[str, params.Params]
    residuals_by_trial: np.ndarray
    trials: list[RawTrial]
    uncertainty: dict = dataclasses.field(default_factory=dict)   # how the intervals were made (see fit/README.md)
    sensor_errors: dict = dataclasses.field(default_factory=dict)  # trial id -> profiled sensor errors (sensor_error_table)
    chi_square: dict = dataclasses.field(default_factory=dict)     # the cost against noise alone (chi_square_check)


def residual_rms(r_t: np.ndarray, batch: TrialData, cfg: FitConfig) -> dict[str, float]:
    """RMS of the unweighted residuals per channel group over all trials (mm and N*m)."""
    n_t, m = batch.t_meas.shape
    rd = r_t[:, : m * 3].reshape(n_t, m, 3) * cfg.displacement_noise_m
    rt = r_t[:, m * 3:].reshape(n_t, m, 5) * cfg.torque_noise_nm
    wd = batch.d_weight > 0
    wt = batch.t_weight > 0
    out = {f"d{i + 1}_mm": float(np.sqrt(np.mean(rd[..., i][wd[..., i]] ** 2)) * 1e3) for i in range(3)}
    out.update({f"T{i + 1}_nm": float(np.sqrt(np.mean(rt[..., i][wt[..., i]] ** 2))) for i in range(5)})
    return out


def sensor_error_table(layout: FitLayout, gains: np.ndarray, offsets: np.ndarray, cfg: FitConfig) -> dict:
    """Per trial the sensor errors the fit profiled out (``residuals.sensor_errors``): torque offsets [N*m]
    and draw-wire gains, by channel; only those the recipe fits."""
    out = {}
    for tid, g, o in zip(layout.trials, gains, offsets):
        entry = {}
        if cfg.torque_offsets:
            entry["torque_offset_nm"] = {f"T{i + 1}": float(v) for i, v in enumerate(o)}
        if cfg.draw_wire_gain_sd > 0:
            entry["draw_wire_gain"] = {f"d{i + 1}": float(v) for i, v in enumerate(g)}
        out[tid] = entry
    return out


def chi_square_check(r_t: np.ndarray, batch: TrialData, n_unknowns: int, cfg: FitConfig) -> dict:
    """The weighted cost at the optimum against what the stated noise alone gives, with a verdict.

    With white noise of the stated levels, ``chi2 = sum r^2`` over the weighted samples follows a
    chi-square distribution with ``nu = samples - fitted - profiled sensor errors`` degrees of
    freedom (mean ``nu``, sd ``sqrt(2 nu)``).  "Noise alone" within 3 sd or within 10 % of ``nu``
    (with thousands of samples 3 sd is 5 %, finer than the model reproduces noise: the drives'
    feed-forward is built from the measured torques and takes up part of their noise, the torques'
    mean square is 0.8-0.9 at the truth); above that, model error (or noise levels understated);
    below, the noise levels are overstated.  Per channel group, the mean square of the weighted
    residuals (1 for noise alone).
    """
    n_t, m = batch.t_meas.shape
    rd = r_t[:, : m * 3].reshape(n_t, m, 3)[batch.d_weight > 0]
    rt = r_t[:, m * 3:].reshape(n_t, m, 5)[batch.t_weight > 0]
    chi2 = float(rd @ rd + rt @ rt)
    profiled = n_t * (5 * cfg.torque_offsets + 3 * (cfg.draw_wire_gain_sd > 0))
    nu = max(rd.size + rt.size - n_unknowns - profiled, 1)
    ratio, z = chi2 / nu, (chi2 - nu) / math.sqrt(2.0 * nu)
    groups = {"d": float(np.mean(rd ** 2)) if rd.size else None, "T": float(np.mean(rt ** 2)) if rt.size else None}
    by = ", ".join(f"{k} {v:.3g}" for k, v in groups.items() if v is not None)
    if abs(z) <= 3.0 or abs(ratio - 1.0) <= 0.1:
        verdict = (f"noise alone: chi^2 = {chi2:.0f} for {nu} degrees of freedom ({ratio:.3f} of its expected "
                   f"value, {z:+.1f} sd); no model error is detectable at the stated noise levels")
    elif z > 0:
        verdict = (f"model error (or noise levels stated too low): chi^2 = {chi2:.0f} is {ratio:.2f} times its "
                   f"expected {nu} ({z:+.0f} sd); the residuals are {math.sqrt(ratio):.2f}x the stated noise "
                   f"(mean square per group: {by})")
    else:
        verdict = (f"noise levels stated too high: chi^2 = {chi2:.0f} is {ratio:.2f} of its expected {nu} "
                   f"({z:+.0f} sd); the residuals are {math.sqrt(ratio):.2f}x the stated noise (mean square per "
                   f"group: {by}); state the sensors' levels, or leave them out of the recipe to have them estimated")
    return {"chi2": chi2, "dof": int(nu), "ratio": ratio, "z": z, "mean_square": groups, "verdict": verdict}


def results_document(result: FitResult, cfg: FitConfig) -> dict:
    """params.json: a complete parameter set (device + cohort-mean participant values) with 95 % CIs.

    ``parameters`` loads with ``paramfile.load`` (extra keys are ignored there).
    ``participants`` holds each participant's fitted values and intervals (``ci95_method``, ``ci95_linear``
    and ``ci95_open`` -- an open side is at the parameter's bound -- where the recipe's ``profile`` made it a
    profile likelihood), ``trials`` the channel
    delays fitted per trial, ``sensor_errors`` the sensor offsets and gains profiled out per trial,
    ``cohort`` the mean and spread of every participant parameter (the prior of the new-patient
    workflow, :func:`load_prior`), the rest is diagnostics (``chi_square``: :func:`chi_square_check`).
    """
    lay = result.layout
    lo, hi = result.ci95
    labels = lay.labels()
    profiled = result.uncertainty.get("profile", {})

    def entry(name, j):
        e = {"value": float(result.x[j]), "unit": unit_of(name), "ci95": [float(lo[j]), float(hi[j])]}
        if "profile" in profiled.get(labels[j], {}):   # the profile likelihood's (identify/profile.py), the linear one beside it
            p = profiled[labels[j]]
            e.update(ci95_method="profile likelihood", ci95_linear=p["linear"], ci95_open=p["open"])
        return e
    per_part = {pid: {} for pid in lay.participants}
    per_trial = {tid: {} for tid in lay.trials}
    for j, lab in enumerate(labels):
        if "/" in lab:
            owner, name = lab.split("/", 1)
            (per_trial if name in OFFSET_NAMES else per_part)[owner][name] = entry(name, j)
    cohort = {}
    for name in lay.participant_names:
        vals = np.array([per_part[p][name]["value"] for p in lay.participants])
        cohort[name] = {"mean": float(vals.mean()), "std": float(vals.std(ddof=1)) if vals.size > 1 else None,
                        "unit": unit_of(name)}
    first = result.params_by_participant[lay.participants[0]]
    mean_values = {n: c["mean"] for n, c in cohort.items()}
    complete = params.from_flat(mean_values, first) if len(lay.participants) > 1 else first
    params_out = {n: {"value": v, "unit": units.unit_of(n)} for n, v in params.to_flat(complete).items()}
    for j, lab in enumerate(labels):
        if "/" not in lab:
            params_out[lab] = entry(lab, j)
    if len(lay.participants) == 1:
        for name, e in per_part[lay.participants[0]].items():
            params_out[name] = e
    fitted = set(lay.device_names) | set(lay.participant_names)
    for n, e in params_out.items():
        e["fitted"] = n in fitted
    return {
        "format": params.FORMAT, "version": params.FORMAT_VERSION, "parameters": params_out,
        "participants": per_part, "cohort": cohort, "trials": per_trial,
        "sensor_errors": result.sensor_errors,
        "diagnostics": {
            "iterations": result.iterations, "converged": result.converged,
            "cost_history": result.cost_history, "wall_time_s": result.wall_time_s,
            "residual_rms": result.residual_rms, "trials": [t.trial_id for t in result.trials],
            "uncertainty": result.uncertainty, "chi_square": result.chi_square,
            "identifiability": {"singular_values": [float(s) for s in result.singular_values],
                                "weak_directions": result.identifiability},
            "config": dataclasses.asdict(cfg),
        },
    }


FIT_FORMAT = "coexos-id/fit"
CHECKPOINT = "checkpoint.json"
# what a fit of an earlier version (no manifest) wrote, by name
_EARLIER_FIT = re.compile(r"(params\.json|checkpoint\.json|fitted_scene\.xml|participants/[^/]+\.json|"
                          r"report/(report\.html|(trial|loop)_\d+\.png|trace\.png|correlation\.png))")


def _is_fit_document(path: Path, keys: tuple[str, ...]) -> bool:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and all(k in doc for k in keys)


def fit_files(out_dir: Path | str) -> list[str] | None:
    """The files (relative paths) an earlier fit wrote in ``out_dir`` ([] for a new or empty folder), or
    None where ``out_dir`` is not a fit's: a file, or a folder with files and no fit manifest.

    Without a manifest (a fit of an earlier version, or one killed before it wrote its results) the
    folder is a fit's if it holds a fit's params.json or checkpoint.json and nothing but the names a
    fit writes (and the temporary files of a killed write)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        return None
    listed = fileio.manifest_files(out, FIT_FORMAT)
    if listed is not None:
        return [fileio.MANIFEST, *listed]
    present = fileio.files_under(out)
    ours = [f for f in present if _EARLIER_FIT.fullmatch(f)]
    names = ours + ["params.json", CHECKPOINT, "fitted_scene.xml", fileio.MANIFEST]
    others = [f for f in present if f not in ours and not fileio.is_temporary_of(f, names)]
    if not present or not others and (_is_fit_document(out / "params.json", ("parameters", "diagnostics"))
                                      or _is_fit_document(out / CHECKPOINT, ("labels", "u"))):
        return ours
    return None


def check_out_dir(out_dir: Path | str, *, overwrite: bool = False, resume: bool = False,
                  starting: bool = True) -> list[str]:
    """Refuse a results folder the fit must not write into; return what an earlier fit wrote there.

    A regular file or a folder that is no fit's (:func:`fit_files`) is refused (:class:`FitError`, nothing
    is changed); a fit's folder with results -- or, ``starting`` (before the fit runs), a checkpoint -- is
    refused unless ``overwrite`` or ``resume`` (:class:`FileExistsError`)."""
    out = Path(out_dir)
    blocking = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise FitError(f"{out}: {blocking} is a file, not a folder; choose a new or empty folder for --out")
    owned = fit_files(out)
    if owned is None and not out.is_dir():
        raise FitError(f"{out}: is a file, not a folder; --out names the folder the fit writes params.json, "
                       f"participants/ and report/ into: choose a new or empty folder")
    if owned is None:
        entries = sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir())
        shown = ", ".join(entries[:5]) + (f" (+{len(entries) - 5} more)" if len(entries) > 5 else "")
        raise FitError(f"{out}: not a fit's results folder (it holds {shown} and no fit manifest.json); choose a "
                       f"new or empty folder for --out -- nothing was changed")
    if not (overwrite or resume) and (out / "params.json").exists():
        raise FileExistsError(f"{out / 'params.json'} exists; pass --overwrite (or --resume) or choose another --out")
    if starting and not (overwrite or resume) and (out / CHECKPOINT).exists():
        raise FileExistsError(f"{out} holds an unfinished fit ({CHECKPOINT}); pass --resume to continue it or "
                              f"--overwrite to start again")
    return owned


def write_results(result: FitResult, cfg: FitConfig, out_dir: Path, *, overwrite: bool = False,
                  inputs: dict | None = None) -> dict:
    """Write params.json, one complete parameter file per participant, the fitted MJCF, the report and the
    folder's manifest; then remove what an earlier fit wrote there and this one did not (:func:`check_out_dir`
    first).  ``inputs``: what the report and the manifest name as the fit's inputs (dataset, recipe, prior)."""
    from coexos_id.identify import report
    from coexos_id.model import build
    out_dir = Path(out_dir)
    old = check_out_dir(out_dir, overwrite=overwrite, starting=False)
    target = out_dir / "params.json"
    doc = results_document(result, cfg)
    fileio.dumps_json(doc, str(target))          # a non-finite value is refused before anything is written
    about = report.provenance(inputs)
    planned = (["params.json", "fitted_scene.xml"] + [f"participants/{pid}.json" for pid in result.params_by_participant]
               + [f"report/{n}" for n in report.file_names(result)])
    # listed before they are written: a write killed half-way leaves a folder that is still the fit's
    fileio.write_manifest(out_dir, FIT_FORMAT, set(old) | set(planned), **about)
    fileio.write_json_atomic(target, doc)
    paths = {"params": target}
    for pid, p in result.params_by_participant.items():
        f = out_dir / "participants" / f"{pid}.json"
        paramfile.save(p, f, overwrite=True, extra={"participant": pid, "source": str(target)})
        paths[f"participant {pid}"] = f
    mjcf = out_dir / "fitted_scene.xml"
    build.export_mjcf(paramfile.load(target), mjcf, overwrite=True)
    paths["mjcf"] = mjcf
    paths["report"] = report.write_report(result, cfg, out_dir / "report", about=about)
    wrote = planned + ([CHECKPOINT] if (out_dir / CHECKPOINT).exists() else [])
    fileio.remove_stale(out_dir, old, wrote)
    fileio.write_manifest(out_dir, FIT_FORMAT, wrote, **about)
    return paths


def load_prior(path: Path | str) -> tuple[params.Params, dict[str, float]]:
    """A ``--prior`` file (a cohort fit's params.json) -> (its parameters, {flat name: cohort std}).

    The parameters are the start and the fixed device values of a new-patient fit; the cohort's
    spread of each participant parameter (``cohort.NAME.std``, as :func:`results_document` writes
    it), where there is one, is the width of its Gaussian prior.
    """
    path = Path(path)
    p = paramfile.load(path)
    cohort = json.loads(path.read_text()).get("cohort", {})
    if not isinstance(cohort, dict) or not all(isinstance(c, dict) for c in cohort.values()):
        raise FitError(f"{path}: 'cohort' must map parameter names to {{'mean', 'std', 'unit'}} (as "
                       "`coexos-id fit` writes it); remove it to use the parameters without a prior")
    std = {}
    for n, c in cohort.items():
        v = c.get("std")
        if v is None:
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise FitError(f"{path}: cohort.{n}.std must be a non-negative number, got {v!r}")
        if v > 0:
            std[n] = float(v)
    return p, std
