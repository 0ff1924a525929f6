"""Adding a trial to a dataset: the trial file and its manifest entry, written together or not at all.

``import-csv`` (a lab system's export, converted first) and ``add-trial`` (a trial file the tool
wrote: a controlled session's ``trial.parquet``, ``import-can``'s output, ``simulate``'s) both end
here.  The manifest that would result is checked as ``validate`` checks it before anything is
written; an existing trial of the same id is replaced only with ``overwrite``.
"""

from __future__ import annotations

import dataclasses
import types
from pathlib import Path

from coexos_id.data import datasets, trialio
from coexos_id.data.manifest import check_before_write, parse_trial, write_manifest
from coexos_id.data.problems import DatasetError, DatasetProblem
from coexos_id.data.schema import MANIFEST, Manifest, ParticipantInfo, StreamInfo, TrialInfo
from coexos_id.data.validate import check_columns


@dataclasses.dataclass(frozen=True)
class ImportRequest:
    """Where and as what to store an imported trial."""
    dataset: Path
    trial_id: str
    participant: str
    spec: object                    # protocol.TrialSpec, session_plan.SessionTrial, or their fields
    new_participant: ParticipantInfo | None = None
    sample_rate_hz: float | None = None
    align: bool = False
    overwrite: bool = False


def _manifest_and_participants(req: ImportRequest) -> tuple[Manifest, dict[str, ParticipantInfo]]:
    root = Path(req.dataset)
    if (root / MANIFEST).exists():
        manifest = datasets.load(root, validate_files=False).manifest
    else:
        manifest = Manifest((), (), name=root.name)
    parts = {p.id: p for p in manifest.participants}
    if req.participant not in parts:
        if req.new_participant is None:
            raise DatasetError([DatasetProblem(
                str(root / MANIFEST), f"unknown participant {req.participant!r}: add it to the manifest, "
                                      f"or give --side, --sex, --height, --weight and --l0 to create it")], root)
        parts[req.participant] = req.new_participant
    elif req.new_participant is not None and req.new_participant != parts[req.participant]:
        raise DatasetError([DatasetProblem(
            str(root / MANIFEST), f"participant {req.participant!r} exists with other values; "
                                  f"leave out the participant options to use it as it is")], root)
    if req.trial_id in {t.id for t in manifest.trials} and not req.overwrite:
        raise FileExistsError(f"trial {req.trial_id!r} is already in {root / MANIFEST}; pass --overwrite to replace it")
    return manifest, parts


def check_request(req: ImportRequest) -> None:
    """What ``add_trial`` would refuse about the dataset and the participant, before any conversion."""
    _manifest_and_participants(req)


def add_trial(req: ImportRequest, columns: dict, sample_rate_hz: float, meta: dict,
              streams: dict[str, StreamInfo] | None = None) -> TrialInfo:
    """Write ``columns`` as the trial ``req.trial_id`` of ``req.dataset`` and list it in the manifest."""
    root = Path(req.dataset)
    manifest, parts = _manifest_and_participants(req)
    spec = req.spec
    rel = f"trials/{req.trial_id}.parquet"
    info = TrialInfo(id=req.trial_id, participant=req.participant, experiment=spec.experiment,
                     plane_deg=float(spec.plane_deg), elbow_deg=float(spec.elbow_deg),
                     locked=tuple(spec.locked), strapped=tuple(spec.strapped), sample_rate_hz=sample_rate_hz,
                     file=rel, streams=types.MappingProxyType(streams or {}))
    meta = {**meta, "trial": info.id, "participant": info.participant, "experiment": info.experiment,
            "plane_deg": info.plane_deg, "elbow_deg": info.elbow_deg, "locked": list(info.locked),
            "strapped": list(info.strapped), "sample_rate_hz": info.sample_rate_hz,
            "side": parts[req.participant].side}
    existing = {t.id for t in manifest.trials}
    trials = tuple(info if t.id == info.id else t for t in manifest.trials) if info.id in existing \
        else manifest.trials + (info,)
    new = dataclasses.replace(manifest, participants=tuple(parts.values()), trials=trials)
    check_before_write(new, root / MANIFEST)          # what validate would reject is refused before any write
    trialio.write_trial(root / rel, columns, meta, overwrite=req.overwrite)
    write_manifest(root, new, overwrite=True)
    return info


SETUP_FIELDS = ("experiment", "plane_deg", "elbow_deg", "locked", "strapped", "sample_rate_hz")


def add_trial_file(path: str | Path, req_of_meta) -> tuple[TrialInfo, dict]:
    """Add a trial file the tool wrote to a dataset; its set-up (experiment, plane, elbow, locks, cuffs,
    sample rate) comes from the file's own metadata.  ``req_of_meta(setup)`` -> the ``ImportRequest``
    (``setup``: those fields, as a namespace).  Returns ``(TrialInfo, the file's metadata)``."""
    path = Path(path)
    columns, meta = trialio.read_trial(path)
    missing = [f for f in SETUP_FIELDS if f not in meta]
    if missing:
        raise DatasetError([DatasetProblem(str(path), f"the file's metadata has no {', '.join(missing)}: it was "
                                           "not written by coexos-id (import a lab export with import-csv)")], path)
    entry = {"id": "new", "participant": "p", "file": "trials/new.parquet", **{f: meta[f] for f in SETUP_FIELDS}}
    _, problems = parse_trial(entry, "trial", str(path), {"p": "right"})
    problems += check_columns(str(path), columns, float(meta["sample_rate_hz"]) if not problems else None)
    if problems:
        raise DatasetError(problems, path)
    keep = {k: v for k, v in columns.items() if k in trialio.COLUMNS}
    setup = types.SimpleNamespace(**{f: meta[f] for f in SETUP_FIELDS})
    req = req_of_meta(setup)
    extra = {k: v for k, v in meta.items() if k in ("session", "protocol", "source", "seed")}
    extra["added_from"] = path.name
    return add_trial(req, keep, float(meta["sample_rate_hz"]), extra), meta
