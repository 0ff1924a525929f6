"""A session file simulated for one participant, written as a dataset (``coexos-id simulate --session``).

Every trial of the session (``experiments.session_plan``) is simulated with the participant's
parameters in its own condition, measured through the sensor models (``experiments.sensors``:
quantised encoders, torque noise and bias, draw-wire gain and noise, the streams' delays; as
``simulate-cohort`` does) and written as one trial file; ``manifest.json`` lists the participant
(the measured set-up taken from the parameters) and the trials, with experiment label
``designed`` (or the paper's I-IV for a paper trial in the session).  ``validate`` accepts the
folder and ``fit`` fits it.

Randomness: a trial's sensors draw from ``SeedSequence(seed, spawn_key=(2, crc32(trial id)))``: the
same trial and seed, the same draws, whatever else the session holds.
Everything is written into a temporary folder beside ``out`` first, validated, and moved into place.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np

from coexos_id.data import cohort, trialio
from coexos_id.data.datasets import validate
from coexos_id.data.manifest import write_manifest
from coexos_id.data.population import rng_for
from coexos_id.data.schema import MANIFEST, PARTICIPANT_OPTIONAL, Manifest, ParticipantInfo, StreamInfo, TrialInfo
from coexos_id.experiments import sensors, session_plan
from coexos_id.model import names

SOURCE = "coexos-id simulate --session"
SAMPLE_RATE_HZ = 100.0          # the logged rate (simulate-cohort's default)


def participant_from_params(p, pid: str = "P01", side: str = "right", sex: str = "male") -> ParticipantInfo:
    """The participant whose parameters ``p`` are: the measured set-up (l0, segment lengths, straps, d0)
    from ``p``, stature and mass the reference ones (``params.default_params``')."""
    from coexos_id.model import params
    from coexos_id.model.anthropometry import REFERENCE_HEIGHT_M, REFERENCE_WEIGHT_KG
    flat = params.to_flat(p)
    return ParticipantInfo(id=pid, side=side, sex=sex, height_m=REFERENCE_HEIGHT_M,
                           weight_kg=REFERENCE_WEIGHT_KG, l0_m=flat["shoulder.l0_m"],
                           **{k: flat[f] for k, f in PARTICIPANT_OPTIONAL.items()})


def simulate_session(session: session_plan.Session, p, out: str | os.PathLike, *, session_file: str = "session",
                     side: str = "right", seed: int = 0, participant: str = "P01", backend: str = "auto",
                     sensor_model: sensors.SensorModel = sensors.SensorModel(), overwrite: bool = False,
                     params_file: str = "defaults", progress: Callable[[str], None] | None = None,
                     timestep_s: float = cohort.CohortConfig.timestep_s) -> Path:
    """Simulate, measure and write every trial of ``session`` for parameters ``p``: the dataset ``out``.

    As ``simulate-cohort`` does: simulated at ``timestep_s`` (1 ms divided by a whole number; default the
    cohort generator's 0.25 ms, which its torques need: ``datasets/README.md``, "Simulation"), logged at
    1 kHz, and sampled from that log at 100 Hz with the sensors' delays.

    Refuses an existing ``out`` that is a file or a non-empty folder unless ``overwrite``, and even
    then one that this function did not write (FileExistsError; nothing is changed)."""
    from coexos_id.experiments import simulate as experiments
    progress = progress or (lambda line: None)
    out = Path(out)
    _check_out(out, overwrite)
    cohort.check_timestep(timestep_s)
    if bad := [t.id for t in session.trials if not _valid_id(t.id)]:
        raise ValueError(f"trial id(s) {bad}: a dataset's trial id starts with a letter or digit")
    info = participant_from_params(p, participant, side)
    sim = experiments.simulator(side, info.sex, cohort.log_substeps(timestep_s), timestep_s)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}-"))
    try:
        trials = []
        progress(f"simulating {len(session.trials)} trial(s) of {session_file} ...")
        for _, j, traj in experiments.trial_rollouts(sim, [p], session.trials, backend=backend, progress=progress):
            if not np.isfinite(traj.qpos).all():
                raise FloatingPointError(f"trial {session.trials[j].id}: the simulation diverged (non-finite "
                                         "state); check the parameters")
            trials.append((j, _write_trial(tmp, session.trials[j], sim, traj, info, session_file, seed, sensor_model)))
        manifest = Manifest((info,), tuple(t for _, t in sorted(trials, key=lambda x: x[0])),
                            session.name or f"session {session_file}",
                            f"made by `{SOURCE} {session_file} --seed {seed}`; parameters: {params_file}")
        write_manifest(tmp, manifest)
        if problems := validate(tmp):
            raise RuntimeError("the simulated dataset does not validate (a bug; please report):\n  "
                               + "\n  ".join(map(str, problems[:20])))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _valid_id(tid: str) -> bool:
    return tid[:1].isalnum()


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} is a file; --out names a dataset folder")
    if not out.exists() or not any(out.iterdir()):
        return
    if not overwrite:
        raise FileExistsError(f"{out} exists and is not empty; pass --overwrite to replace it")
    if not written_here(out):
        raise FileExistsError(f"{out}: not written by `{SOURCE}` (--overwrite replaces only its own output); "
                              "nothing was changed -- choose another folder")


def written_here(path: Path) -> bool:
    """Whether the folder ``path`` is a dataset this module wrote (its manifest's description says so)."""
    import json
    try:
        doc = json.loads((Path(path) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and str(doc.get("description", "")).startswith(f"made by `{SOURCE}")


def _write_trial(root: Path, trial: session_plan.SessionTrial, sim, traj, part: ParticipantInfo, session_file: str,
                 seed: int, sensor_model: sensors.SensorModel) -> TrialInfo:
    import zlib
    qa = traj.qpos[:, list(sim.idx.active_qpos)]
    d = traj.qpos[:, list(sim.idx.slider_qpos)][:, :3]
    m = sensors.measure(traj.time_s, qa, traj.q_ref, traj.torque_sensor_nm, d, SAMPLE_RATE_HZ,
                        rng_for(seed, 2, zlib.crc32(trial.id.encode())), sensor_model)
    info = TrialInfo(id=trial.id, participant=part.id, experiment=trial.experiment, plane_deg=trial.plane_deg,
                     elbow_deg=trial.elbow_deg, locked=trial.locked, strapped=trial.strapped,
                     sample_rate_hz=SAMPLE_RATE_HZ, file=f"trials/{trial.id}.parquet",
                     streams=types.MappingProxyType({s: StreamInfo(c) for s, c in cohort.stream_columns().items()}))
    cols = {trialio.TIME: m.time_s}
    for i, jn in enumerate(names.ACTIVE_JOINTS):
        cols[f"angle_{jn}_rad"], cols[f"torque_{jn}_nm"], cols[f"ref_{jn}_rad"] = (
            m.angles_rad[:, i], m.torques_nm[:, i], m.ref_rad[:, i])
    for i, c in enumerate(trialio.DISPLACEMENTS):
        cols[c] = m.d_m[:, i]
    meta = {"trial": info.id, "participant": part.id, "experiment": info.experiment, "plane_deg": info.plane_deg,
            "elbow_deg": info.elbow_deg, "locked": list(info.locked), "strapped": list(info.strapped),
            "sample_rate_hz": SAMPLE_RATE_HZ, "side": part.side,
            "protocol": session_plan.session_document(session_plan.Session((trial,)))["trial"][0],
            "session": {"file": session_file, "trial": trial.id}, "source": SOURCE, "seed": seed,
            "timestep_s": float(sim.dt)}
    trialio.write_trial(root / info.file, cols, meta)
    return info

