"""The parameter file: ``{"format", "version", "parameters": {flat name: {"value", "unit"}}}`` (JSON).

Every JSON file the package writes with parameters (defaults, truth, fit results) holds this
``parameters`` object; :func:`parse_parameters` reads one with every problem named at once
(unknown names, units, non-numbers, missing names, values outside the physical bounds).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from coexos_id import fileio
from coexos_id.model import params
from coexos_id.model.units import unit_fix, unit_of


def save(p: params.Params, path: str | os.PathLike, *, overwrite: bool = False, extra: dict | None = None) -> Path:
    """Write ``{"format", "version", "parameters": {name: {"value", "unit"}}}`` atomically."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    doc = {"format": params.FORMAT, "version": params.FORMAT_VERSION,
           "parameters": {n: {"value": v, "unit": unit_of(n)} for n, v in params.to_flat(p).items()}}
    doc.update(extra or {})
    fileio.write_json_atomic(path, doc)
    return path


# Fields besides format/version/parameters that the package's writers put in a parameter file (fit
# results, bench calibrations, per-participant files), and the fields of one entry.  Other names are
# allowed (a tool may add its own), except ones that look like a misspelling of these.
TOP_FIELDS = ("format", "version", "parameters", "participants", "cohort", "trials", "sensor_errors",
              "diagnostics", "participant", "source", "description", "seed", "note", "notes")
ENTRY_FIELDS = ("value", "unit", "ci95", "fitted", "sd", "bench", "note")


def _misspelt(names, known) -> list[str]:
    """``name (did you mean 'x'?)`` for each of ``names`` not in ``known`` but close to one of them."""
    import difflib
    out = []
    for n in names:
        if n not in known and (close := difflib.get_close_matches(str(n), known, n=1, cutoff=0.75)):
            out.append(f"{n!r} (did you mean {close[0]!r}?)")
    return out


def load(path: str | os.PathLike, base: params.Params | None = None, *, require_all: bool = True) -> params.Params:
    """Read a parameter file; every problem (format, version, fields, names, units, bounds) is reported
    at once, each with the file and the parameter or field name."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise params.ParameterError(f"{path}: no such parameter file") from None
    except IsADirectoryError:
        raise params.ParameterError(f"{path}: is a folder, not a parameter file") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise params.ParameterError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("parameters"), dict):
        raise params.ParameterError(f'{path}: expected an object with a "parameters" object inside; write a '
                                    f'complete file with `coexos-id params --defaults`')
    problems = []
    if doc.get("format") != params.FORMAT:
        problems.append(f"'format' is {doc.get('format')!r}, expected {params.FORMAT!r}")
    if isinstance(doc.get("version"), bool) or doc.get("version") != params.FORMAT_VERSION:
        problems.append(f"'version' is {doc.get('version')!r}; this coexos-id reads version {params.FORMAT_VERSION}")
    if bad := _misspelt(doc, TOP_FIELDS):
        problems.append(f"unknown field(s) {', '.join(bad)}")
    try:
        p = parse_parameters(doc["parameters"], str(path), base, require_all=require_all)
    except params.ParameterError as e:
        problems.append(str(e).removeprefix(f"{path}: "))
    if problems:
        raise params.ParameterError(f"{path}: " + "; ".join(problems))
    return p


def parse_parameters(entries: dict, source: str, base: params.Params | None = None, *,
                     require_all: bool = True) -> params.Params:
    """``{name: {"value", "unit"}}`` -> Params on top of ``base``; every problem named in one ``ParameterError``."""
    base = params.default_params() if base is None else base
    known = params.flat_names(base)
    problems, values = [], {}
    for name, entry in entries.items():
        if name not in known:
            problems.append(f"unknown parameter {name!r}")
            continue
        if not isinstance(entry, dict) or "value" not in entry or "unit" not in entry:
            hint = _misspelt(entry, ENTRY_FIELDS) if isinstance(entry, dict) else []
            problems.append(f'{name}: expected {{"value": number, "unit": "{unit_of(name)}"}}'
                            + (f", found field(s) {', '.join(hint)}" if hint else ""))
            continue
        if bad := _misspelt(entry, ENTRY_FIELDS):
            problems.append(f"{name}: unknown field(s) {', '.join(bad)}")
        unit, value = entry["unit"], entry["value"]
        if unit != unit_of(name):
            hint = unit_fix(unit) if isinstance(unit, str) else ""
            problems.append(f"{name}: unit {unit!r} given, expected {unit_of(name)!r}"
                            + (f" ({hint})" if hint else ""))
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"{name}: value {value!r} is not a number")
            continue
        values[name] = float(value)
    if require_all:
        missing = [n for n in known if n not in entries]
        if missing:
            problems.append(f"missing parameter(s) {missing[:6]}{' ...' if len(missing) > 6 else ''} "
                            f"({len(missing)} in all); write a complete file with `coexos-id params --defaults`")
    p = params.from_flat(values, base, source)
    try:
        params.check(p, source)                 # the bounds of the values that could be read, reported too
    except params.ParameterError as e:
        problems.append(str(e).removeprefix(f"{source}: "))
    if problems:
        raise params.ParameterError(f"{source}: " + "; ".join(problems))
    return p
