"""What a sweep file may hold: one dataclass per table, checked by :func:`coexos_id.fileio.check_table`.

Each dataclass's fields are the table's keys, their annotations the types, and ``metadata`` the
choices and bounds; :mod:`coexos_id.sweep.config` reads the file through them and checks what
depends on several keys.
"""

from __future__ import annotations

import dataclasses

from coexos_id.model import names

DESIGNS = ("grid", "lhs", "sobol")
METRIC_GROUPS = ("d_max", "loop_area", "torque", "cuff_force", "range")
PHASES_HELP = "0 settle, 1 ramp, 2 hold, 3 elevation, 4 hold, 5 descent, 6 hold"
# physics.backend.BACKENDS, spelled here so that checking a file imports no engine (a test holds them equal)
BACKENDS = ("auto", "native", "mjx")


class SweepConfigError(ValueError):
    """A sweep configuration that cannot be run; the message names the file and key."""


def _field(default, **meta):
    return dataclasses.field(default=default, metadata=meta)


def _chunk_size(raw):
    if raw == "auto":
        return None
    if isinstance(raw, bool) or not isinstance(raw, int) or raw < 1:
        raise ValueError(f'{raw!r}: expected "auto" or an integer >= 1')
    return raw


def _metric_groups(raw):
    if not isinstance(raw, list) or not raw:
        raise ValueError(f"expected a non-empty list of {list(METRIC_GROUPS)}")
    if bad := [m for m in raw if m not in METRIC_GROUPS]:
        raise ValueError(f"unknown metric group(s) {bad}; choose from {list(METRIC_GROUPS)}")
    return tuple(m for m in METRIC_GROUPS if m in raw)


def _window(raw):
    if raw == "all":
        return tuple(range(7))
    if (not isinstance(raw, list) or not raw
            or not all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= 6 for k in raw)):
        raise ValueError(f'{raw!r}: expected "all" or a list of protocol phases 0-6 ({PHASES_HELP})')
    return tuple(sorted(set(raw)))


@dataclasses.dataclass(frozen=True)
class SweepTable:
    """``[sweep]``: what is swept and on whom."""
    name: str | None = None                   # default: the file's stem
    design: str = _field("lhs", choices=DESIGNS)
    n_samples: int | None = _field(None, min=1)
    seed: int = _field(0, min=0)
    base_params: str | None = None
    side: str = _field("right", choices=names.SIDES)
    sex: str = _field("male", choices=names.SEXES)
    substeps: int = _field(10, min=1)


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """``[run]``: execution only, never the results (the backend's only to rounding)."""
    backend: str = _field("auto", choices=BACKENDS)              # auto: native when JAX computes on the CPU
    x64: bool = False
    chunk_size: int | None = _field(None, parse=_chunk_size)     # None = auto
    max_chunk_size: int | None = _field(None, min=1)   # None: 4096 per accelerator, 64 per CPU device, native 16/thread
    memory_fraction: float = _field(0.6, gt=0.0, max=0.95)
    memory_limit_gb: float | None = _field(None, gt=0.0)

    @property
    def memory_limit_bytes(self) -> int | None:
        return None if self.memory_limit_gb is None else int(self.memory_limit_gb * 2**30)


@dataclasses.dataclass(frozen=True)
class MetricsTable:
    """``[metrics]``: which metric groups, over which protocol phases."""
    include: tuple[str, ...] = _field(METRIC_GROUPS, parse=_metric_groups)
    window_phases: tuple[int, ...] = _field((3, 4, 5), parse=_window)


@dataclasses.dataclass(frozen=True)
class OutputTable:
    """``[output]``: what is stored besides the metrics."""
    trajectories: bool = False
    trajectory_every: int = _field(1, min=1)


@dataclasses.dataclass(frozen=True)
class AxisEntry:
    """One entry of ``[parameters]``: ``range`` (with ``steps`` for a grid) or ``values``, and the unit."""
    range: tuple[float, ...] | None = None
    values: tuple[float, ...] | None = None
    unit: str | None = None
    steps: int | None = _field(None, min=2)
    scale: str = _field("linear", choices=("linear", "log"))


@dataclasses.dataclass(frozen=True)
class ExperimentTable:
    """One ``[[experiments]]`` table: ``protocol.experiment(name, **options)``, a label and a horizon."""
    name: str | None = None
    label: str | None = None
    seconds: float | None = _field(None, gt=0.0)
    plane_deg: float | None = None
    elbow_deg: float | None = None
    released: bool | None = None
    locked: tuple[str, ...] | None = None
    strapped: tuple[str, ...] | None = None
    phi_start_deg: float | None = None
    phi_peak_deg: float | None = None
    speed_deg_s: float | None = None
    hold_s: float | None = None
    settle_s: float | None = None
