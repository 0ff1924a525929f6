"""The bus layout of a profile: one CAN channel, or two, each with its own SYNC.

``[bus] layout = "single"`` (the default): every node on one channel.  ``layout = "two"``: the joints
of ``second_bus_joints`` on a second channel, the other joints, the draw-wire module and the e-stop
node on the first; each channel has its own SYNC at the profile's rate, the master's heartbeat and
its own wire-time budget (``schedule.check_schedule`` checks each).  One 1 Mbit/s channel carries
five drives at 500 Hz; ``controller/coexos_two_bus.toml`` splits them 2 + 3 for 800 Hz (a channel
of three drives does not fit 1 kHz either: ``controller/README.md``, "Two buses").
"""

from __future__ import annotations

from coexos_id.control.cycle import SYNC_SOURCES
from coexos_id.model import names

LAYOUTS = ("single", "two")


def check_bus(problems: list[str], bus: dict, joints, draw, est) -> None:
    """The [bus] table's cross-checks (``bus``: its values read so far; ``joints``: the
    ``JointProfile`` list; ``draw``/``est``: the draw-wire and e-stop profiles or ``None``)."""
    ids = [j.node_id for j in joints] + ([draw.node_id] if draw else [])
    if bus.get("master_node_id") in ids:
        problems.append(f"[bus] master_node_id = {bus['master_node_id']} collides with a drive's node id")
    if draw and draw.node_id in [j.node_id for j in joints]:
        problems.append(f"[draw_wire] node_id = {draw.node_id} collides with a drive's node id")
    if "heartbeat_timeout_ms" in bus and "drive_heartbeat_ms" in bus and bus["heartbeat_timeout_ms"] <= 2 * bus["drive_heartbeat_ms"]:
        problems.append(f"[bus] heartbeat_timeout_ms = {bus['heartbeat_timeout_ms']} must exceed twice "
                        f"drive_heartbeat_ms = {bus['drive_heartbeat_ms']} (one lost heartbeat is not a fault)")
    if ("drive_consumer_timeout_ms" in bus and "master_heartbeat_ms" in bus
            and bus["drive_consumer_timeout_ms"] <= 2 * bus["master_heartbeat_ms"]):
        problems.append(f"[bus] drive_consumer_timeout_ms = {bus['drive_consumer_timeout_ms']} must exceed twice "
                        f"master_heartbeat_ms = {bus['master_heartbeat_ms']}")
    if est and (est.cob_id & 0x780) in (0x000, 0x080, 0x580, 0x600, 0x700):
        problems.append(f"[estop] cob_id = 0x{est.cob_id:X} is reserved (NMT, SYNC/EMCY, SDO or heartbeat)")
    check_layout(problems, bus)


def check_layout(problems: list[str], bus: dict) -> None:
    """``sync_source``, ``layout`` and ``second_bus_joints`` of [bus]."""
    if bus.get("sync_source", "loop") not in SYNC_SOURCES:
        problems.append(f"[bus] sync_source = {bus['sync_source']!r} must be one of {', '.join(SYNC_SOURCES)}")
    layout, second = bus.get("layout", "single"), tuple(bus.get("second_bus_joints", ()))
    if layout not in LAYOUTS:
        problems.append(f"[bus] layout = {layout!r} must be one of {', '.join(LAYOUTS)}")
    elif layout == "single" and second:
        problems.append("[bus] second_bus_joints needs layout = \"two\"")
    elif layout == "two":
        unknown = [j for j in second if j not in names.ACTIVE_JOINTS]
        if unknown or len(set(second)) != len(second):
            problems.append(f"[bus] second_bus_joints = {list(second)!r}: joints are {', '.join(names.ACTIVE_JOINTS)}, "
                            f"each named once")
        elif not 0 < len(second) < len(names.ACTIVE_JOINTS):
            problems.append("[bus] layout = \"two\" needs second_bus_joints: some joints, not all (the rest, the "
                            "draw-wire module and the e-stop node stay on the first channel)")


def joint_buses(profile) -> tuple[int, ...]:
    """The bus (0: first channel, 1: second) of each joint, in the profile's joint order."""
    second = set(profile.bus.second_bus_joints) if profile.bus.layout == "two" else set()
    return tuple(int(j.name in second) for j in profile.joints)


def n_buses(profile) -> int:
    return 2 if profile.bus.layout == "two" else 1


def bus_joints(profile, b: int) -> list[int]:
    """Indices (profile order) of the joints on bus ``b``."""
    return [i for i, x in enumerate(joint_buses(profile)) if x == b]
