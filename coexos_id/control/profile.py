"""Device profiles: the bus, the drives, the safety limits and the mode gains, from TOML.

A profile (``controller/coexos.toml``) is read once, checked completely (every problem in one
error naming the file, the table and the key) and turned into frozen dataclasses.  It is the only
source of every limit the safety layer enforces, so the parser is strict: unknown keys are errors
(a typo in ``torque_limit_nm`` must not silently fall back to a default), values must lie in
physical ranges, software position limits must lie inside the joint ranges of the MJCF, and the bus
schedule must fit the cycle on a real bus.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import numpy as np

from coexos_id.control import bus_layout, schedule
from coexos_id.control import units
from coexos_id.control.schedule import frame_bits, schedule_us  # noqa: F401 (re-exported)
from coexos_id.control.task_limits import TASK_DEFAULTS, TASK_SCHEMA, TaskProfile
from coexos_id.fileio import read_toml
from coexos_id.model import names

CONTROLLER_DIR = Path(__file__).resolve().parent.parent.parent / "controller"
DEFAULT_PROFILE = CONTROLLER_DIR / "coexos.toml"
EXO_MJCF = CONTROLLER_DIR.parent / "models" / "coexos.xml"     # the joint ranges the limits are checked against
MODES = ("passive", "transparent", "assist", "resistance")
# The simulated device's participants (sim.plant.Participant; simulation only).
PARTICIPANTS = ("relaxed", "active", "adapting")
# Software position limits may reach this far beyond a joint range of the MJCF: the device rests on
# mechanical end stops (R2 = 0 with the arm hanging), and resting there must not be a fault.
END_STOP_MARGIN_RAD = 0.1


class ProfileError(ValueError):
    """A device profile that cannot be used; the message names the file, table and key."""


@dataclasses.dataclass(frozen=True)
class JointProfile:
    name: str
    node_id: int
    motor_rated_torque_nm: float      # 0x6076 (the bus carries it in mN*m)
    gear_ratio: float
    encoder_counts_per_rev: int       # counts of 0x6064 per output revolution (motor side: increments x gear)
    direction: int                    # +1 or -1: sign of the drive's counts relative to the MJCF joint
    zero_offset_counts: int           # counts at joint angle 0
    torque_limit_nm: float
    velocity_limit_rad_s: float
    position_min_rad: float
    position_max_rad: float
    slew_limit_nm_per_s: float
    kp_nm_per_rad: float
    kd_nm_s_per_rad: float
    velocity_unit: str = "counts_s"   # unit of 0x606C: counts_s, rpm, drpm, crpm, mrpm, urpm (units.py)
    velocity_side: str = "output"     # output, or motor (0x606C x gear ratio)
    encoder_side: str = "output"      # where the position sensor is: output, or motor (0x608F checked)
    velocity_encoder_counts_per_rev: int = 0   # motor-side counts_s: the velocity sensor's counts (0x6090)
    motor_rated_current_a: float = 0.0         # 0x6075, for drives scaling torque by current (0: not stated)
    torque_sensor: str = "torque_actual"   # torque_actual (0x6077), analog_input (drive object), node (own PDO)
    torque_sensor_index: int = 0x6077      # analog_input: the drive's object mapped into TPDO1 (16 bit)
    torque_sensor_subindex: int = 0
    torque_sensor_nm_per_count: float = 0.0  # analog_input / node: output N*m per count
    torque_sensor_cob_id: int = 0          # node: COB-ID of the sensor node's synchronous PDO
    torque_sensor_byte: int = 0            # node: byte offset of this joint's INTEGER16 in that PDO

    @property
    def rated_torque_nm(self) -> float:
        """Output torque at 1000 per mille of target torque (0x6071) and torque actual (0x6077)."""
        return self.motor_rated_torque_nm * self.gear_ratio

    @property
    def rad_s_per_velocity_unit(self) -> float:
        """Output joint velocity [rad/s] per unit of 0x606C, signed like the position (``direction``)."""
        return units.rad_s_per_velocity_unit(self)

    @property
    def sensor_nm_per_count(self) -> float:
        """Output torque [N*m] per count of the configured torque sensor (0x6077: per mille of rated)."""
        return self.rated_torque_nm * 1e-3 if self.torque_sensor == "torque_actual" else self.torque_sensor_nm_per_count


@dataclasses.dataclass(frozen=True)
class BusProfile:
    bitrate: int
    sync_hz: float
    master_node_id: int
    master_heartbeat_ms: int
    drive_heartbeat_ms: int
    heartbeat_timeout_ms: int
    drive_consumer_timeout_ms: int
    feedback_wait_fraction: float
    compute_budget_us: float
    stuffing_allowance: float
    boot_timeout_s: float
    sync_source: str = "loop"                 # "loop": the loop sends SYNC; "periodic": the interface's task (cycle.py)
    layout: str = "single"                    # "single", or "two" channels, each with its own SYNC (bus_layout.py)
    second_bus_joints: tuple[str, ...] = ()   # layout "two": the joints on the second channel

    @property
    def period_s(self) -> float:
        return 1.0 / self.sync_hz


@dataclasses.dataclass(frozen=True)
class SafetyProfile:
    stale_feedback_cycles: int
    soft_start_s: float
    rest_check_s: float
    rest_velocity_rad_s: float
    rest_tolerance_nm: float
    rest_tolerance_fraction: float
    spike_margin: float
    enable_timeout_s: float
    virtual_wall_rad: float


@dataclasses.dataclass(frozen=True)
class ModeProfile:
    name: str
    friction_gain: float
    arm_support: float
    misalignment_gain: float
    tunnel_rad: float = 0.0
    assist_gain: float = 0.0
    viscous_nm_s_per_rad: tuple[float, ...] = (0.0,) * 5


@dataclasses.dataclass(frozen=True)
class DrawWireProfile:
    node_id: int
    eds: Path
    m_per_count: float


@dataclasses.dataclass(frozen=True)
class EStopProfile:
    cob_id: int
    timeout_ms: int
    required: bool


@dataclasses.dataclass(frozen=True)
class DeviceProfile:
    path: Path
    name: str
    drive_eds: Path
    bus: BusProfile
    safety: SafetyProfile
    joints: tuple[JointProfile, ...]          # order names.ACTIVE_JOINTS
    modes: dict[str, ModeProfile]
    draw_wire: DrawWireProfile | None
    estop: EStopProfile | None
    task: TaskProfile = TaskProfile()         # comfort limits of a task (optional [task]; task_limits.py)

    def array(self, field: str) -> np.ndarray:
        """A per-joint field as a (5,) float array, e.g. ``array("torque_limit_nm")``."""
        return np.array([float(getattr(j, field)) for j in self.joints])

    @property
    def rated_torque_nm(self) -> np.ndarray:
        return np.array([j.rated_torque_nm for j in self.joints])

    def with_sync_hz(self, sync_hz: float) -> "DeviceProfile":
        """The same profile at another control rate (checked like the file's value)."""
        problems: list[str] = []
        _check_range(problems, "bus", "sync_hz", sync_hz, 10.0, 1000.0)
        if problems:
            raise ProfileError(f"{self.path}: " + "; ".join(problems))
        return dataclasses.replace(self, bus=dataclasses.replace(self.bus, sync_hz=float(sync_hz)))

    def node_ids(self) -> list[int]:
        ids = [j.node_id for j in self.joints]
        if self.draw_wire is not None:
            ids.append(self.draw_wire.node_id)
        return ids


# ---------------------------------------------------------------------------
# Schema: key -> (type, lo, hi).  Every key is required unless it has a default in `_OPTIONAL`.

_NUM = (int, float)
_BUS = {"bitrate": (int, 10_000, 1_000_000), "sync_hz": (_NUM, 10.0, 1000.0),
        "master_node_id": (int, 1, 127), "master_heartbeat_ms": (int, 1, 1000),
        "drive_heartbeat_ms": (int, 1, 1000), "heartbeat_timeout_ms": (int, 2, 5000),
        "drive_consumer_timeout_ms": (int, 2, 5000), "feedback_wait_fraction": (_NUM, 0.05, 0.95),
        "compute_budget_us": (_NUM, 0.0, 10_000.0), "stuffing_allowance": (_NUM, 0.0, 0.25),
        "boot_timeout_s": (_NUM, 0.1, 60.0), "sync_source": (str, None, None), "layout": (str, None, None),
        "second_bus_joints": (tuple, None, None)}
_BUS_OPTIONAL = {"sync_source": "loop", "layout": "single", "second_bus_joints": ()}
_SAFETY = {"stale_feedback_cycles": (int, 1, 100), "soft_start_s": (_NUM, 0.0, 30.0),
           "rest_check_s": (_NUM, 0.0, 10.0), "rest_velocity_rad_s": (_NUM, 1e-4, 1.0),
           "rest_tolerance_nm": (_NUM, 0.0, 50.0), "rest_tolerance_fraction": (_NUM, 0.0, 1.0),
           "spike_margin": (_NUM, 1.0, 100.0), "enable_timeout_s": (_NUM, 0.01, 10.0),
           "virtual_wall_rad": (_NUM, 0.0, 0.5)}
_JOINT = {"node_id": (int, 1, 127), "motor_rated_torque_nm": (_NUM, 1e-3, 100.0),
          "gear_ratio": (_NUM, 1.0, 1000.0), "encoder_counts_per_rev": (int, 16, 2**31 - 1),
          "direction": (int, -1, 1), "zero_offset_counts": (int, -2**31, 2**31 - 1),
          "torque_limit_nm": (_NUM, 0.0, 500.0), "velocity_limit_rad_s": (_NUM, 0.01, 20.0),
          "position_min_rad": (_NUM, -2 * math.pi, 2 * math.pi), "position_max_rad": (_NUM, -2 * math.pi, 2 * math.pi),
          "slew_limit_nm_per_s": (_NUM, 1.0, 1e5), "kp_nm_per_rad": (_NUM, 0.0, 2e4),
          "kd_nm_s_per_rad": (_NUM, 0.0, 2e3)}
_JOINT_OPTIONAL = {f.name: f.default for f in dataclasses.fields(JointProfile) if f.default is not dataclasses.MISSING}
_JOINT_SCHEMA = {**_JOINT, "velocity_unit": (str, None, None), "velocity_side": (str, None, None),
                 "encoder_side": (str, None, None), "velocity_encoder_counts_per_rev": (int, 0, 2**31 - 1),
                 "motor_rated_current_a": (_NUM, 0.0, 1000.0),
                 "torque_sensor": (str, None, None), "torque_sensor_index": (int, 0x2000, 0x6FFF),
                 "torque_sensor_subindex": (int, 0, 255), "torque_sensor_nm_per_count": (_NUM, 0.0, 10.0),
                 "torque_sensor_cob_id": (int, 0, 0x7FF), "torque_sensor_byte": (int, 0, 6)}
_MODE = {"friction_gain": (_NUM, 0.0, 1.0), "arm_support": (_NUM, 0.0, 1.0), "misalignment_gain": (_NUM, 0.0, 1.0),
         "tunnel_rad": (_NUM, 0.0, 1.0), "assist_gain": (_NUM, 0.0, 1.0),
         "viscous_nm_s_per_rad": (list, 0.0, 100.0)}
_MODE_OPTIONAL = {"tunnel_rad": 0.0, "assist_gain": 0.0, "viscous_nm_s_per_rad": [0.0] * 5}
_DRAW = {"node_id": (int, 1, 127), "eds": (str, None, None), "m_per_count": (_NUM, 1e-8, 1e-2)}
_ESTOP = {"cob_id": (int, 1, 0x7FF), "timeout_ms": (int, 1, 10_000), "required": (bool, None, None)}


def _check_range(problems, table, key, value, lo, hi):
    if lo is not None and not lo <= value <= hi:
        problems.append(f"[{table}] {key} = {value!r} is outside [{lo:g}, {hi:g}]")


def _read_table(problems: list[str], doc: dict, table: str, schema: dict, optional: dict | None = None) -> dict:
    """Typed values of one TOML table; every problem appended to ``problems``."""
    optional = optional or {}
    raw = doc
    for part in table.split("."):
        raw = raw.get(part) if isinstance(raw, dict) else None
    if not isinstance(raw, dict):
        problems.append(f"missing table [{table}]")
        return {}
    out: dict[str, Any] = {}
    for key in sorted(set(raw) - set(schema)):
        problems.append(f"[{table}] unknown key {key!r} (known: {', '.join(schema)})")
    for key, (typ, lo, hi) in schema.items():
        if key not in raw:
            if key in optional:
                out[key] = optional[key]
                continue
            problems.append(f"[{table}] missing key {key!r}")
            continue
        value = raw[key]
        if typ is tuple:                          # a list of names
            if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
                problems.append(f"[{table}] {key} = {value!r} must be a list of names, e.g. [\"R4\", \"R5\"]")
                continue
            out[key] = tuple(value)
            continue
        if typ is list:
            if not (isinstance(value, list) and len(value) == 5 and all(isinstance(v, _NUM) and not isinstance(v, bool)
                                                                       for v in value)):
                problems.append(f"[{table}] {key} must be a list of 5 numbers (one per joint R1-R5)")
                continue
            for j, v in zip(names.ACTIVE_JOINTS, value):
                _check_range(problems, table, f"{key}[{j}]", float(v), lo, hi)
            out[key] = [float(v) for v in value]
            continue
        if typ is bool:
            if not isinstance(value, bool):
                problems.append(f"[{table}] {key} = {value!r} must be true or false")
                continue
        elif typ is str:
            if not isinstance(value, str):
                problems.append(f"[{table}] {key} = {value!r} must be a string")
                continue
        elif isinstance(value, bool) or not isinstance(value, typ if isinstance(typ, tuple) else (typ,)):
            kind = "an integer" if typ is int else "a number"
            problems.append(f"[{table}] {key} = {value!r} must be {kind}")
            continue
        if typ not in (bool, str):
            if isinstance(value, float) and not math.isfinite(value):
                problems.append(f"[{table}] {key} = {value!r} is not finite")
                continue
            _check_range(problems, table, key, value, lo, hi)
        out[key] = value
    return out


def load_profile(path: str | Path = DEFAULT_PROFILE, *, real_bus: bool = True) -> DeviceProfile:
    """Read and check a device profile.

    ``real_bus``: also require the bus schedule (SYNC, every PDO, compute) to fit the cycle;
    the simulated bus has no bandwidth limit, so the simulation passes ``False``.
    """
    path = Path(path)
    if not path.exists():
        raise ProfileError(f"{path}: no such device profile (the default is {DEFAULT_PROFILE})")
    doc = read_toml(path, "device profile", ProfileError)
    problems: list[str] = []
    known_tables = {"device", "bus", "safety", "joints", "modes", "draw_wire", "estop", "task"}
    for key in sorted(set(doc) - known_tables):
        problems.append(f"unknown table [{key}] (known: {', '.join(sorted(known_tables))})")
    dev = _read_table(problems, doc, "device", {"name": (str, None, None), "drive_eds": (str, None, None)})
    bus = _read_table(problems, doc, "bus", _BUS, _BUS_OPTIONAL)
    safety = _read_table(problems, doc, "safety", _SAFETY)
    joints_doc = doc.get("joints", {})
    if isinstance(joints_doc, dict):
        for key in sorted(set(joints_doc) - set(names.ACTIVE_JOINTS)):
            problems.append(f"[joints] unknown joint {key!r} (joints are {', '.join(names.ACTIVE_JOINTS)})")
    joints = []
    for j in names.ACTIVE_JOINTS:
        vals = _read_table(problems, doc, f"joints.{j}", _JOINT_SCHEMA, _JOINT_OPTIONAL)
        if len(vals) == len(_JOINT_SCHEMA):
            joints.append(JointProfile(name=j, **vals))
    modes = {}
    modes_doc = doc.get("modes", {})
    if isinstance(modes_doc, dict):
        for key in sorted(set(modes_doc) - set(MODES)):
            problems.append(f"[modes] unknown mode {key!r} (modes are {', '.join(MODES)})")
    for m in MODES:
        vals = _read_table(problems, doc, f"modes.{m}", _MODE, _MODE_OPTIONAL)
        if len(vals) == len(_MODE):
            vals["viscous_nm_s_per_rad"] = tuple(vals["viscous_nm_s_per_rad"])
            modes[m] = ModeProfile(name=m, **vals)
    draw = est = None
    if "draw_wire" in doc:
        vals = _read_table(problems, doc, "draw_wire", _DRAW)
        if len(vals) == len(_DRAW):
            draw = DrawWireProfile(vals["node_id"], (path.parent / vals["eds"]).resolve(), float(vals["m_per_count"]))
            if not draw.eds.is_file():
                problems.append(f"[draw_wire] eds = {vals['eds']!r}: no such file next to the profile")
    task = TaskProfile(**_read_table(problems, doc, "task", TASK_SCHEMA, TASK_DEFAULTS)) if "task" in doc else TaskProfile()
    if "estop" in doc:
        vals = _read_table(problems, doc, "estop", _ESTOP)
        if len(vals) == len(_ESTOP):
            est = EStopProfile(**vals)
    drive_eds = (path.parent / dev["drive_eds"]).resolve() if "drive_eds" in dev else path
    if "drive_eds" in dev and not drive_eds.is_file():
        problems.append(f"[device] drive_eds = {dev['drive_eds']!r}: no such file next to the profile")

    if len(joints) == 5:
        _check_joints(problems, joints, float(safety.get("virtual_wall_rad", 0.0)))
    if bus and safety:
        bus_layout.check_bus(problems, bus, joints, draw, est)
    if problems:
        raise ProfileError(f"{path}: " + "; ".join(problems))
    profile = DeviceProfile(path=path, name=dev["name"], drive_eds=drive_eds, bus=BusProfile(**bus),
                            safety=SafetyProfile(**safety), joints=tuple(joints), modes=modes,
                            draw_wire=draw, estop=est, task=task)
    if real_bus:
        check_schedule(profile)
    return profile


@functools.lru_cache(maxsize=1)
def _mjcf_ranges() -> dict[str, tuple[float, float]]:
    """Ranges of R1-R5 in ``models/coexos.xml`` (compiled by MuJoCo directly: no JAX here)."""
    import mujoco
    m = mujoco.MjModel.from_xml_path(str(EXO_MJCF))
    return {j: tuple(float(x) for x in m.jnt_range[m.joint(j).id]) for j in names.ACTIVE_JOINTS}


def _check_joints(problems: list[str], joints: list[JointProfile], wall: float) -> None:
    ranges = _mjcf_ranges()
    ids = [j.node_id for j in joints]
    for j in joints:
        t = f"joints.{j.name}"
        if j.direction not in (-1, 1):
            problems.append(f"[{t}] direction = {j.direction} must be 1 or -1")
        if j.torque_limit_nm > j.rated_torque_nm:
            problems.append(f"[{t}] torque_limit_nm = {j.torque_limit_nm:g} exceeds the rated output torque "
                            f"{j.rated_torque_nm:g} N*m (motor_rated_torque_nm x gear_ratio)")
        lo, hi = ranges[j.name]
        m = END_STOP_MARGIN_RAD
        if not lo - m <= j.position_min_rad < j.position_max_rad <= hi + m:
            problems.append(f"[{t}] position limits [{j.position_min_rad:g}, {j.position_max_rad:g}] rad must be "
                            f"increasing and within {m:g} rad of the joint's range [{lo:.4g}, {hi:.4g}] rad "
                            f"in models/coexos.xml")
        if 2 * wall >= j.position_max_rad - j.position_min_rad:
            problems.append(f"[{t}] the position range is narrower than twice [safety] virtual_wall_rad")
        units.check_units(problems, t, j)
        if ids.count(j.node_id) > 1:
            problems.append(f"[{t}] node_id = {j.node_id} is used by another joint")


def check_schedule(profile: DeviceProfile) -> dict:
    """Raise :class:`ProfileError` if one cycle's traffic does not fit the SYNC period (``schedule``)."""
    try:
        return schedule.check_schedule(profile)
    except schedule.ScheduleError as e:
        raise ProfileError(str(e)) from None
