"""The bus schedule of one control cycle at the profile's rate: wire time of SYNC, TPDOs and RPDOs.

Pure functions of a loaded profile (``profile.DeviceProfile``, not imported: the profile module
calls :func:`check_schedule` when it reads a profile for a real bus).
"""

from __future__ import annotations

import math


class ScheduleError(ValueError):
    """One cycle's traffic does not fit the SYNC period (``profile.check_schedule`` re-raises it as
    ``ProfileError``)."""


# Time a drive takes from SYNC to the start of its TPDOs (sampling, PDO assembly), allowed on top of
# the wire time when the feedback wait is checked.  An allowance, not a datasheet figure: measure the
# real drives' (SYNC -> their first TPDO, from the bus log) and keep this above it.
DRIVE_LATENCY_US = 150.0


def frame_bits(n_bytes: int, stuffing: float) -> float:
    """Bits on the wire of one CAN 2.0A data frame with ``n_bytes`` of data, incl. 3 bits of
    interframe space, plus the expected stuffing (``stuffing`` x the stuffable bits)."""
    stuffable = 34 + 8 * n_bytes
    return 47 + 8 * n_bytes + stuffing * stuffable


def bus_schedule_us(profile, b: int = 0) -> dict[str, float]:
    """Duration of one cycle's traffic on bus ``b`` [us]: SYNC, every synchronous TPDO, compute,
    every RPDO of the nodes on it (``bus_layout``: the draw-wire module is on the first bus).

    The RPDOs of cycle k must reach the drives before SYNC k+1, and the controller can only start
    computing when every TPDO is in, so the three add up.  Heartbeats (every ~10 ms) are averaged in;
    the master's heartbeat goes out on every bus.
    """
    from coexos_id.control import bus_layout, cia402
    bp = profile.bus
    bit_us = 1e6 / bp.bitrate
    s = bp.stuffing_allowance
    tpdo_bytes = [cia402.pdo_bytes(m) for m in cia402.TPDO_MAPPING]
    rpdo_bytes = [cia402.pdo_bytes(m) for m in cia402.RPDO_MAPPING]
    joints = bus_layout.bus_joints(profile, b)
    n = len(joints)
    draw = profile.draw_wire is not None and b == 0
    t_sync = frame_bits(0, s) * bit_us
    t_tx = n * sum(frame_bits(k, s) for k in tpdo_bytes) * bit_us
    if draw:
        t_tx += frame_bits(2 * len(cia402.DRAW_WIRE_CHANNELS), s) * bit_us
    t_rx = n * sum(frame_bits(k, s) for k in rpdo_bytes) * bit_us
    n_hb = n + 1 + draw
    t_hb = n_hb * frame_bits(1, s) * bit_us * (bp.period_s / (bp.drive_heartbeat_ms * 1e-3))
    total = t_sync + t_tx + bp.compute_budget_us + t_rx + t_hb
    return {"bus": b, "joints": [profile.joints[i].name for i in joints], "sync_us": t_sync, "tpdo_us": t_tx,
            "compute_us": bp.compute_budget_us, "rpdo_us": t_rx, "heartbeat_us": t_hb, "total_us": total,
            "period_us": bp.period_s * 1e6, "margin_us": bp.period_s * 1e6 - total,
            "feedback_us": t_sync + t_tx + DRIVE_LATENCY_US,
            "feedback_wait_us": bp.feedback_wait_fraction * bp.period_s * 1e6,
            "load_percent": 100.0 * (total - bp.compute_budget_us) / (bp.period_s * 1e6)}


def schedule_us(profile) -> dict:
    """One cycle's schedule of the busiest bus (:func:`bus_schedule_us`'s keys), and ``buses``: every
    bus's (one per channel of the profile's ``[bus] layout``)."""
    from coexos_id.control import bus_layout
    buses = [bus_schedule_us(profile, b) for b in range(bus_layout.n_buses(profile))]
    worst = max(buses, key=lambda x: (x["total_us"], x["feedback_us"]))
    return {**worst, "buses": buses}


def check_schedule(profile) -> dict:
    """Raise :class:`ScheduleError` if one cycle's traffic does not fit the SYNC period on any bus;
    :func:`schedule_us` when it fits."""
    out = schedule_us(profile)
    for s in out["buses"]:
        _check_bus(profile, s, len(out["buses"]))
    return out


def _check_bus(profile, s: dict, n_buses: int) -> None:
    where = f" on bus {s['bus'] + 1} of {n_buses} ({', '.join(s['joints'])})" if n_buses > 1 else ""
    n = len(s["joints"])
    if s["total_us"] > s["period_us"]:
        fastest = 1e6 / s["total_us"]
        hint = ("" if n_buses > 1 else " or put the drives on two buses ([bus] layout = \"two\", "
                "controller/coexos_two_bus.toml)")
        raise ScheduleError(
            f"{profile.path}: [bus] sync_hz = {profile.bus.sync_hz:g}: one cycle{where} needs {s['total_us']:.0f} us "
            f"(SYNC {s['sync_us']:.0f} + {n} drives' TPDOs {s['tpdo_us']:.0f} + compute {s['compute_us']:.0f} + "
            f"RPDOs {s['rpdo_us']:.0f} + heartbeats {s['heartbeat_us']:.0f}) at {profile.bus.bitrate / 1e3:g} kbit/s "
            f"but the period is {s['period_us']:.0f} us; use sync_hz <= {math.floor(fastest):d}{hint}")
    if s["feedback_wait_us"] < s["feedback_us"]:
        p = profile.bus
        need = s["feedback_us"] / s["period_us"]
        raise ScheduleError(
            f"{profile.path}: [bus] feedback_wait_fraction = {p.feedback_wait_fraction:g} waits {s['feedback_wait_us']:.0f} us "
            f"for the TPDOs but SYNC + every TPDO{where} take {s['sync_us'] + s['tpdo_us']:.0f} us of wire time plus "
            f"{DRIVE_LATENCY_US:.0f} us of drive latency at {p.bitrate / 1e3:g} kbit/s; use feedback_wait_fraction >= "
            f"{math.ceil(need * 100) / 100:.2f} or a lower sync_hz")
