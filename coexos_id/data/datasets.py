"""Logged experiments: load a dataset into typed trials, or list every problem it has.

A dataset is a directory (``datasets/README.md`` is the authoritative schema)::

    DATASET/manifest.json          participants and trials
    DATASET/trials/<trial>.parquet one file per trial (``coexos_id.data.trialio`` format)

:func:`validate` collects *every* problem of a dataset -- manifest fields,
missing or extra channels, non-finite values, time that is not strictly
increasing, a sample rate that disagrees with the manifest, values outside the
physical ranges, unit mistakes, manifest/file disagreement -- each with the
file, column and rows.  :func:`load` validates and returns a :class:`Dataset`
whose trials are plain NumPy arrays with typed, frozen metadata.

The pieces: :mod:`~coexos_id.data.schema` (the typed metadata), :mod:`~coexos_id.data.manifest`
(reading and writing ``manifest.json``), :mod:`~coexos_id.data.validate` (the checks of trial
files), :mod:`~coexos_id.data.problems` (what a problem names).
"""

from __future__ import annotations

import dataclasses
import os
import types
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from coexos_id.data import trialio
from coexos_id.data.manifest import read_manifest
from coexos_id.data.problems import DatasetError, DatasetProblem
from coexos_id.data.schema import Manifest, ParticipantInfo, TrialInfo
from coexos_id.data.validate import check_files


@dataclasses.dataclass(frozen=True)
class Trial:
    """One loaded trial: read-only NumPy arrays in SI, and its metadata."""
    info: TrialInfo
    participant: ParticipantInfo
    time_s: np.ndarray              # (T,)
    angles_rad: np.ndarray          # (T, 5) R1-R5
    torques_nm: np.ndarray          # (T, 5) R1-R5
    d_m: np.ndarray                 # (T, 3) d1-d3
    optional: types.MappingProxyType  # further channels present in the file, by column name
    file_meta: types.MappingProxyType

    @property
    def n_samples(self) -> int:
        return int(self.time_s.size)

    def channel(self, column: str) -> np.ndarray:
        """Any column by its schema name."""
        if column == trialio.TIME:
            return self.time_s
        for cols, arr in ((trialio.ANGLES, self.angles_rad), (trialio.TORQUES, self.torques_nm),
                          (trialio.DISPLACEMENTS, self.d_m)):
            if column in cols:
                return arr[:, cols.index(column)]
        if column in self.optional:
            return self.optional[column]
        raise KeyError(f"trial {self.info.id} has no column {column!r}")


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True)
class Dataset:
    root: Path
    manifest: Manifest

    def trial(self, tid: str) -> Trial:
        info = self.manifest.trial(tid)
        path = self.root / info.file
        cols, meta = trialio.read_trial(path)
        return Trial(info=info, participant=self.manifest.participant(info.participant),
                     time_s=_frozen(cols[trialio.TIME]),
                     angles_rad=_frozen(np.stack([cols[c] for c in trialio.ANGLES], axis=1)),
                     torques_nm=_frozen(np.stack([cols[c] for c in trialio.TORQUES], axis=1)),
                     d_m=_frozen(np.stack([cols[c] for c in trialio.DISPLACEMENTS], axis=1)),
                     optional=types.MappingProxyType({c: _frozen(v) for c, v in cols.items()
                                                      if c not in trialio.REQUIRED}),
                     file_meta=types.MappingProxyType(meta))

    def trials(self, participant: str | None = None) -> Iterator[Trial]:
        for t in self.manifest.trials:
            if participant is None or t.participant == participant:
                yield self.trial(t.id)


def load(root: str | os.PathLike, *, validate_files: bool = True) -> Dataset:
    """Read and validate a dataset; raises :class:`DatasetError` listing every problem."""
    root = Path(root)
    manifest, problems = read_manifest(root)
    if validate_files and manifest is not None:
        problems += check_files(root, manifest)
    if problems or manifest is None:
        raise DatasetError(problems, root)
    return Dataset(root, manifest)


def validate(root: str | os.PathLike) -> list[DatasetProblem]:
    """Every problem of the dataset at ``root`` (empty list: valid)."""
    root = Path(root)
    manifest, problems = read_manifest(root)
    if manifest is not None:
        problems += check_files(root, manifest)
    return problems
