"""Configuration of the drives and the draw-wire module over SDO: mode 10, unit checks, PDO mapping and
communication parameters, heartbeats.  Every access names the node and the object when it fails
(:class:`MasterError`).  Used by ``bus.Master.configure``; ``profile`` is a ``profile.DeviceProfile``.
"""

from __future__ import annotations

import canopen
import numpy as np

from coexos_id.control import cia402, units


class MasterError(RuntimeError):
    """The bus or a node is not usable; the message names the node and what to check."""


def sdo(name, node, index, sub=None, value=None):
    """Read (``value is None``) or write one object of ``node`` over SDO."""
    try:
        var = node.sdo[index] if sub is None else node.sdo[index][sub]
        if value is None:
            return var.raw
        var.raw = value
        return value
    except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as e:
        what = f"0x{index:04X}" + (f":{sub}" if sub is not None else "")
        raise MasterError(f"{name} (node {node.id}): SDO {'read' if value is None else 'write'} of {what} "
                          f"failed ({e})") from None


def configure_comm(profile, node, name: str = "node") -> None:
    """SYNC period, the master's heartbeat as the node's consumer, the node's own heartbeat."""
    b = profile.bus
    sdo(name, node, cia402.CYCLE_PERIOD, value=int(round(b.period_s * 1e6)))
    sdo(name, node, cia402.CONSUMER_HEARTBEAT, 1, (b.master_node_id << 16) | b.drive_consumer_timeout_ms)
    sdo(name, node, cia402.PRODUCER_HEARTBEAT, value=b.drive_heartbeat_ms)


def configure_drive(profile, j, node) -> None:
    """One drive: cyclic synchronous torque, units checked, reactions, torque limit, PDOs, heartbeats."""
    name = j.name
    modes = sdo(name, node, cia402.SUPPORTED_MODES)
    if not modes & cia402.CST_SUPPORTED_BIT:
        raise MasterError(f"{name} (node {node.id}): supported drive modes 0x{modes:08X} lack cyclic synchronous "
                          f"torque (mode 10); this controller needs it")
    check_units(profile, j, node)
    sdo(name, node, cia402.CONTROLWORD, value=cia402.CW_DISABLE_VOLTAGE)
    sdo(name, node, cia402.MODES_OF_OPERATION, value=cia402.CST)
    sdo(name, node, cia402.QUICK_STOP_OPTION, value=2)
    sdo(name, node, cia402.ABORT_CONNECTION_OPTION, value=3)
    limit = int(min(1000, np.ceil(j.torque_limit_nm / j.rated_torque_nm * 1000)))
    sdo(name, node, cia402.MAX_TORQUE, value=limit)
    sdo(name, node, cia402.TARGET_TORQUE, value=0)
    configure_pdos(profile, node, "tpdo", cia402.tpdo_mapping(j), name)
    configure_pdos(profile, node, "rpdo", cia402.RPDO_MAPPING, name)
    configure_comm(profile, node, name)
    shown = sdo(name, node, cia402.MODES_DISPLAY)
    if shown != cia402.CST:
        raise MasterError(f"{name} (node {node.id}): modes of operation display 0x6061 = {shown} after writing "
                          f"10 (cyclic synchronous torque)")


def check_units(profile, j, node) -> None:
    """Read the drive's unit objects the profile relies on (``units.unit_objects``: 0x6076, 0x60A9,
    0x6075, 0x6091, 0x608F, 0x6090, those its object dictionary has) and refuse any mismatch."""
    od, name = node.object_dictionary, j.name
    read = {}
    for index, sub in units.unit_objects(j):
        if index not in od or (sub and sub not in od[index]):
            if index in units.REQUIRED_OBJECTS:
                raise MasterError(f"{name} (node {node.id}): the profile states 0x{index:04X} (joints.{name}) but "
                                  f"the drive's object dictionary {profile.drive_eds.name} has no 0x{index:04X}; "
                                  f"use the drive's own EDS ([device] drive_eds in {profile.path}) or remove "
                                  f"the key")
            continue
        read[(index, sub)] = sdo(name, node, index, sub if sub else None)
    problems = units.units_mismatch(j, read)
    if problems:
        raise MasterError(f"{name} (node {node.id}): " + "; ".join(problems) + f"; fix [joints.{name}] in "
                          f"{profile.path} or the drive's parameters")


def configure_pdos(profile, node, which: str, mapping, name: str) -> None:
    """Map ``which`` ("tpdo"/"rpdo") PDOs of ``node`` as ``mapping``, synchronous, the rest disabled;
    the fixed codecs checked against the map."""
    pdo = getattr(node, which)
    try:
        for k, pdo_map in pdo.map.items():
            pdo_map.cob_id = pdo_map.predefined_cob_id
            pdo_map.clear()
            if k <= len(mapping):
                for index, sub, bits in mapping[k - 1]:
                    if pdo_map.add_variable(index, sub, bits) is None:
                        raise MasterError(f"{name}: object 0x{index:04X}:{sub} missing from the EDS")
                pdo_map.trans_type = cia402.SYNC_TRANSMISSION
                pdo_map.enabled = True
                if which == "rpdo" and 5 in pdo_map.com_record.od:    # deadline monitoring: a loop that
                    pdo_map.event_timer = profile.bus.drive_consumer_timeout_ms   # stops its RPDOs stops the drives
            else:
                pdo_map.enabled = False
            pdo_map.save()
    except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as e:
        raise MasterError(f"{name} (node {node.id}): PDO configuration failed ({e})") from None
    if which == "tpdo":
        codecs = (cia402.DRAW_WIRE,) if name == "draw-wire" else (cia402.TPDO1, cia402.TPDO2)
    else:
        codecs = (cia402.RPDO1,)
    for k, (m, codec) in enumerate(zip(mapping, codecs)):
        cia402.check_layout(pdo.map[k + 1], m, codec)
