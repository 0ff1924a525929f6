"""Trial files: one Parquet file per trial, time series in SI with units in the column names.

Why Parquet (through pyarrow): columnar and typed (float64 columns stay
float64), compressed, self-describing (the schema and our metadata travel in
the file), readable from every analysis environment (pandas, polars, R's
arrow, MATLAB), and safe to read from untrusted sources -- no pickle, no code.

Columns (``datasets/README.md`` is the authoritative schema)::

    time_s                        monotonic, starts anywhere
    angle_R1_rad ... angle_R5_rad active joint angles (absolute encoders)
    torque_R1_nm ... torque_R5_nm output-side torque sensors
    d1_m, d2_m, d3_m              draw-wire displacements of P1, P2, P3
    optional: d4_m, ref_R*_rad (commanded), current_R*_a (motor currents),
              force_<cuff>_{x,y,z}_n (cuff forces, cuff frame: x, y radial, z axial)

Trial-level facts (experiment, plane, elbow angle, locked joints, strapped
cuffs, sample rate, participant, side, source) are stored as JSON in the
Parquet key-value metadata under ``coexos-id``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from coexos_id import fileio
from coexos_id.model import names

FORMAT = "coexos-id/trial"
FORMAT_VERSION = 1
META_KEY = b"coexos-id"

TIME = "time_s"
ANGLES = tuple(f"angle_{j}_rad" for j in names.ACTIVE_JOINTS)
TORQUES = tuple(f"torque_{j}_nm" for j in names.ACTIVE_JOINTS)
DISPLACEMENTS = ("d1_m", "d2_m", "d3_m")
REQUIRED = (TIME,) + ANGLES + TORQUES + DISPLACEMENTS
REFERENCES = tuple(f"ref_{j}_rad" for j in names.ACTIVE_JOINTS)     # the drives' commanded angles
OPTIONAL = (("d4_m",) + REFERENCES
            + tuple(f"current_{j}_a" for j in names.ACTIVE_JOINTS)
            + tuple(f"force_{c}_{a}_n" for c in names.CUFFS for a in "xyz"))
COLUMNS = REQUIRED + OPTIONAL


class TrialFileError(ValueError):
    """A trial file that cannot be read as a trial; the message names the file and column."""


def one_line(e: BaseException) -> str:
    """A library's error message on one line (pyarrow's span several)."""
    return " ".join(str(e).split())


def write_trial(path: str | os.PathLike, columns: dict[str, np.ndarray], meta: dict, *,
                overwrite: bool = False) -> Path:
    """Write one trial atomically (temporary file + rename); refuses to overwrite unless asked."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    unknown = sorted(set(columns) - set(COLUMNS))
    if unknown:
        raise TrialFileError(f"{path}: unknown column(s) {unknown}; known columns are in datasets/README.md")
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        raise TrialFileError(f"{path}: missing required column(s) {missing}")
    order = [c for c in COLUMNS if c in columns]
    table = pa.table({c: pa.array(np.asarray(columns[c], dtype=np.float64)) for c in order})
    # Statistics in the metadata may be undefined (NaN: an empty stream); JSON holds them as null.
    doc = fileio.nulls_for_non_finite({"format": FORMAT, "version": FORMAT_VERSION, **meta})
    table = table.replace_schema_metadata({META_KEY: fileio.dumps_json(doc, f"{path} (metadata)").encode()})
    fileio.write_atomic(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))
    return path


def read_trial(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Read one trial -> ``(columns, meta)``; raises :class:`TrialFileError` with the file name."""
    path = Path(path)
    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        raise TrialFileError(f"{path}: no such trial file") from None
    except (pa.ArrowException, OSError) as e:
        raise TrialFileError(f"{path}: not a readable Parquet file ({one_line(e)})") from None
    raw = (table.schema.metadata or {}).get(META_KEY)
    try:
        meta = json.loads(raw) if raw else {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise TrialFileError(f"{path}: the '{META_KEY.decode()}' metadata is not valid JSON") from None
    columns = {}
    for name in table.column_names:
        col = table.column(name)
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
            raise TrialFileError(f"{path}: column {name!r} has type {col.type}, expected numbers")
        columns[name] = col.to_numpy(zero_copy_only=False).astype(np.float64)
    return columns, meta
