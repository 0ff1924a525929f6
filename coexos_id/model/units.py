"""Units of parameter names: the SI unit a name's suffix spells (``_n_per_m`` -> N/m), and the fixes of
units people write by mistake."""

from __future__ import annotations

# Units, derived from the name suffix.  Longest suffix first.
_UNIT_SUFFIXES = (
    ("_nm_s_per_rad", "N*m*s/rad"), ("_nm_per_rad", "N*m/rad"), ("_n_s_per_m", "N*s/m"),
    ("_n_per_m", "N/m"), ("_kg_m2", "kg*m^2"), ("_nm", "N*m"), ("_kg", "kg"), ("_n", "N"),
    ("_m", "m"),
)
# Units people write by mistake, and how to convert them.
_UNIT_HINTS = {"N/mm": "multiply by 1000 to get N/m", "mm": "divide by 1000 to get m",
               "N*s/mm": "multiply by 1000 to get N*s/m", "g": "divide by 1000 to get kg",
               "N*m/deg": "multiply by 57.2958 to get N*m/rad", "cm": "divide by 100 to get m",
               "kg*cm^2": "divide by 1e4 to get kg*m^2", "N*mm": "divide by 1000 to get N*m"}


def unit_fix(unit: str) -> str:
    """How to convert a unit people write by mistake into SI (``"N/mm"``: ``"multiply by 1000 to get N/m"``) or ''."""
    return _UNIT_HINTS.get(unit, "")


def unit_of(name: str) -> str:
    """SI unit of a field or flat parameter name, from its suffix."""
    field = name.split(".")[-1]
    for suffix, unit in _UNIT_SUFFIXES:
        if field.endswith(suffix):
            return unit
    raise KeyError(f"parameter name {name!r} has no unit suffix")
