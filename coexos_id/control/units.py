"""The per-joint units of a device profile: the velocity unit and side of 0x606C, and where the
joint's torque sensor is read (issue 22).

``velocity_unit``: ``counts_s`` (counts per second of the output encoder of
``encoder_counts_per_rev``), ``rpm`` or ``mrpm`` (0.001 rpm, e.g. maxon EPOS4 / Synapticon with
0x60A9 = 0xFDB44700); ``velocity_side``: ``output`` or ``motor`` (divided by ``gear_ratio``).
``torque_sensor``: ``torque_actual`` (0x6077, per mille of rated torque -- on most drives computed
from the motor current, zero with the brake on), ``analog_input`` (a drive object mapped into TPDO1,
``torque_sensor_index``/``_subindex``, ``torque_sensor_nm_per_count``) or ``node`` (an INTEGER16 at
``torque_sensor_byte`` of a separate node's PDO ``torque_sensor_cob_id``).
"""

from __future__ import annotations

VELOCITY_UNITS, VELOCITY_SIDES = ("counts_s", "rpm", "mrpm"), ("output", "motor")
TORQUE_SENSORS = ("torque_actual", "analog_input", "node")


def check_units(problems: list[str], t: str, j) -> None:
    """The velocity unit and the torque-sensor source of one joint (``profile.JointProfile``; table
    ``t``), each problem appended to ``problems`` as one line naming the key and what to use."""
    if j.velocity_unit not in VELOCITY_UNITS:
        problems.append(f"[{t}] velocity_unit = {j.velocity_unit!r}: use one of {', '.join(VELOCITY_UNITS)}")
    if j.velocity_side not in VELOCITY_SIDES:
        problems.append(f"[{t}] velocity_side = {j.velocity_side!r}: use output or motor")
    elif j.velocity_unit == "counts_s" and j.velocity_side == "motor":
        problems.append(f"[{t}] velocity_unit = 'counts_s' counts the output encoder: use rpm or mrpm for a "
                        f"motor-side velocity")
    if j.torque_sensor not in TORQUE_SENSORS:
        problems.append(f"[{t}] torque_sensor = {j.torque_sensor!r}: use one of {', '.join(TORQUE_SENSORS)}")
    elif j.torque_sensor != "torque_actual" and j.torque_sensor_nm_per_count <= 0:
        problems.append(f"[{t}] torque_sensor = {j.torque_sensor!r} needs torque_sensor_nm_per_count > 0")
    if j.torque_sensor == "analog_input" and j.torque_sensor_index == 0x6077:
        problems.append(f"[{t}] torque_sensor = 'analog_input' needs torque_sensor_index (the drive's object)")
    if j.torque_sensor == "node" and not 0x181 <= j.torque_sensor_cob_id <= 0x57F:
        problems.append(f"[{t}] torque_sensor = 'node' needs torque_sensor_cob_id, a PDO COB-ID (0x181-0x57F)")
