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


def load(path: str | os.PathLike, base: params.Params | None = None, *, require_all: bool = True) -> params.Params:
    """Read a parameter file; every problem is reported with the file and parameter name."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise params.ParameterError(f"{path}: no such parameter file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise params.ParameterError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("parameters"), dict):
        raise params.ParameterError(f'{path}: expected an object with a "parameters" object inside')
    return parse_parameters(doc["parameters"], str(path), base, require_all=require_all)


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
            problems.append(f'{name}: expected {{"value": number, "unit": "{unit_of(name)}"}}')
            continue
        unit, value = entry["unit"], entry["value"]
        if unit != unit_of(name):
            hint = unit_fix(unit)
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
    if problems:
        raise params.ParameterError(f"{source}: " + "; ".join(problems))
    p = params.from_flat(values, base, source)
    params.check(p, source)
    return p
