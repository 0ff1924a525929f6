"""CAN logs of a two-bus session (``[bus] layout = "two"``): each channel decoded against its own SYNC.

Each channel of a two-bus layout has its own SYNC (``bus_layout``).  A log of such a session holds
both channels' frames (BLF channel 1 and 2 as the session's bus log writes them; python-can reads
them as channel 0 and 1; a candump log names the interfaces), so read as one bus it would give two
SYNC streams and every drive's TPDOs counted after the wrong one.  Here the log's frames are split
by channel (:func:`split_channels`), each channel is decoded on its own (``canlog.decode``, its
TPDOs against its own SYNCs), and the two are joined into one record per cycle
(:func:`merge_channels`): each joint's values from the channel it sits on, the draw-wire module's
from the first.

Which channel of the log is which bus is read from the frames, not from channel numbers: the
channel carrying the TPDOs of the profile's first-channel joints is the first bus, the one carrying
those of ``second_bus_joints`` the second; a channel with TPDOs of joints of both, or a bus no
channel carries, is refused (the log is not of this layout).  A channel without any drive's TPDOs
is ignored.

**Assumed when the SYNCs are paired** (sample k of the trial = cycle k = channel 1's SYNC k and
channel 2's SYNC k, counted from each channel's first SYNC in the log): both channels' SYNC
streams start at the same cycle (the master starts them together: the loop sends every channel's
SYNC of a cycle, or starts the channels' cyclic tasks one after the other before cycle 0) and the
log lost none of them.  The two cyclic tasks need not be in phase, so SYNCs are paired by count,
not by time.  What is checked, where the time stamps are the bus's (not in a lock-step
simulation's log, whose stamps are the wall clock of a simulation that does not run in real time):
the offset of channel 2's SYNC after channel 1's (reported as the stream ``sync.channel2``) keeps
to its value at the start within half a SYNC period; where it moves by a whole period and stays
there (a SYNC missing on one channel: :func:`unpaired_from`) the pairs end, and the importer
refuses the trial there or ends it (``on_gap``).  The trial's time is channel 1's SYNC time (the loop's cycle is the
first channel's SYNC).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from coexos_id.control import bus_layout, cia402
from coexos_id.control.profile import DeviceProfile

PER_DRIVE = ("statusword", "torque_pm", "position", "velocity", "controlword", "target_pm")
PERSIST = 50                  # SYNC pairs a lag shift must last to be a lost SYNC (a sender thread that fell
                              # behind and caught up shifts a few; a lost SYNC every later pair)


class ChannelError(ValueError):
    """A log whose channels do not match the profile's layout (the importer adds the file's name)."""


def offset_stats(x) -> dict:
    """Percentiles of reception offsets [s]: min, p5, median, p95, max and the frame count."""
    x = np.asarray(x, float)
    q = np.percentile(x, [0, 5, 50, 95, 100]) if len(x) else np.full(5, math.nan)
    return dict(zip(("min_s", "p05_s", "median_s", "p95_s", "max_s"), map(float, q))) | {"frames": int(len(x))}


@dataclasses.dataclass(frozen=True)
class CobIds:
    """The COB-IDs of one profile's session: PDOs by drive index, EMCY by joint, everything known."""
    tpdo1: dict
    tpdo2: dict
    rpdo1: dict
    draw_wire: int | None
    emcy: dict
    known: frozenset

    @staticmethod
    def of(profile: DeviceProfile) -> "CobIds":
        joints = profile.joints
        tp1 = {0x180 + j.node_id: i for i, j in enumerate(joints)}
        tp2 = {0x280 + j.node_id: i for i, j in enumerate(joints)}
        rp1 = {0x200 + j.node_id: i for i, j in enumerate(joints)}
        dw_cob = 0x180 + profile.draw_wire.node_id if profile.draw_wire is not None else None
        known = ({cia402.SYNC_COB_ID, cia402.NMT_COB_ID} | set(tp1) | set(tp2) | set(rp1)
                 | {0x700 + j.node_id for j in joints} | {0x80 + j.node_id for j in joints}
                 | {0x580 + j.node_id for j in joints} | {0x600 + j.node_id for j in joints}
                 | {0x700 + profile.bus.master_node_id})
        if profile.draw_wire is not None:
            n = profile.draw_wire.node_id
            known |= {dw_cob, 0x700 + n, 0x80 + n, 0x580 + n, 0x600 + n}
        if profile.estop is not None:
            known.add(profile.estop.cob_id)
        return CobIds(tp1, tp2, rp1, dw_cob, {0x80 + j.node_id: j.name for j in joints}, frozenset(known))

    def pdo(self, cid: int, data: bytes):
        """``(kind, drive index, values)`` of a PDO frame ("tpdo1", "tpdo2", "rpdo1", "dw"), or None."""
        try:
            if cid in self.tpdo1 and len(data) >= cia402.TPDO1.size:
                return "tpdo1", self.tpdo1[cid], cia402.TPDO1.unpack_from(data)
            if cid in self.tpdo2 and len(data) >= cia402.TPDO2.size:
                return "tpdo2", self.tpdo2[cid], cia402.TPDO2.unpack_from(data)
            if cid in self.rpdo1 and len(data) >= cia402.RPDO1.size:
                return "rpdo1", self.rpdo1[cid], cia402.RPDO1.unpack_from(data)
            if cid == self.draw_wire and len(data) >= cia402.DRAW_WIRE.size:
                return "dw", -1, cia402.DRAW_WIRE.unpack_from(data)
        except Exception:
            pass
        return None


def _describe(profile: DeviceProfile, b: int) -> str:
    return ", ".join(profile.joints[i].name for i in bus_layout.bus_joints(profile, b))


def split_channels(messages, profile: DeviceProfile) -> tuple[list[list], dict]:
    """The log's frames per bus of the profile's layout (index 0: the first channel), in log order,
    and ``{bus index: the log's channel}`` (see the module docstring for how they are matched)."""
    ids = CobIds.of(profile)
    on = bus_layout.joint_buses(profile)
    by_channel: dict = {}
    for m in messages:
        by_channel.setdefault(m.channel, []).append(m)
    carries: dict = {}                          # the log's channel -> {bus: joints whose TPDOs it has}
    for ch, msgs in by_channel.items():
        cids = {m.arbitration_id for m in msgs if not m.is_error_frame}
        drives = {ids.tpdo1[c] for c in cids if c in ids.tpdo1} | {ids.tpdo2[c] for c in cids if c in ids.tpdo2}
        for i in sorted(drives):
            carries.setdefault(ch, {}).setdefault(on[i], []).append(profile.joints[i].name)
    where = f"[bus] layout = {profile.bus.layout!r} of {profile.path.name}"
    chosen: dict = {}
    for ch, buses in carries.items():
        if len(buses) > 1:
            raise ChannelError(f"the log's channel {ch!r} carries the TPDOs of {', '.join(buses[0])} (channel 1 of "
                               f"the {where}) and of {', '.join(buses[1])} (channel 2): not a log of this layout "
                               f"(of one bus?); decode it with the profile of the layout it was recorded with")
        (b,) = buses
        if b in chosen:
            raise ChannelError(f"the log's channels {chosen[b]!r} and {ch!r} both carry the TPDOs of channel {b + 1} "
                               f"({_describe(profile, b)}) of the {where}")
        chosen[b] = ch
    missing = [b for b in range(bus_layout.n_buses(profile)) if b not in chosen]
    if missing:
        b = missing[0]
        raise ChannelError(f"no channel of the log carries the TPDOs of {_describe(profile, b)} (channel {b + 1} "
                           f"of the {where}; the log has channel(s) {', '.join(repr(c) for c in by_channel) or 'none'})"
                           f"; decode a log of both channels, or with the profile of the layout it was recorded with")
    return [by_channel[chosen[b]] for b in sorted(chosen)], chosen


def unpaired_from(lag_s: np.ndarray, period_s: float, persist: int = PERSIST) -> int | None:
    """The first SYNC pair from which the channels' SYNC counts no longer belong to the same cycle, or
    None: where the lag of channel 2's SYNC after channel 1's (``lag_s``, per pair) moves by a whole
    SYNC period from its value at the start (the median of the first ``persist`` pairs) and stays
    moved for ``persist`` pairs (or to the end of the log) -- a SYNC missing on one channel; one late
    SYNC alone is not."""
    if len(lag_s) < 2 or not period_s > 0:
        return None
    shift = np.round((lag_s - np.median(lag_s[:persist])) / period_s)
    for k in np.flatnonzero(shift != 0):
        if (shift[k:k + persist] == shift[k]).all():
            return int(k)
    return None


def merge_channels(decs: list[dict], profile: DeviceProfile, *, check_pairs: bool = True) -> dict:
    """One record per cycle of the per-channel decodes (``canlog.decode`` of each :func:`split_channels`
    part): row k = SYNC k of every channel, each joint's values from its own channel, the draw-wire
    module's from the first; the time is the first channel's SYNC's.  ``check_pairs``: end the record
    before the first pair whose SYNCs are of different cycles (:func:`unpaired_from`; its index is
    ``["channels"]["unpaired_from"]``); off for time stamps that are not the bus's (lock-step)."""
    n = min(len(d["t_sync"]) for d in decs)
    lag = decs[1]["t_sync"][:n] - decs[0]["t_sync"][:n]
    period = float(np.median(np.diff(decs[0]["t_sync"][:n]))) if n > 1 else math.nan
    unpaired = unpaired_from(lag, period) if check_pairs else None
    m = n if unpaired is None else unpaired
    on = bus_layout.joint_buses(profile)
    out = {"t_sync": decs[0]["t_sync"][:m]}
    for key in PER_DRIVE:
        out[key] = np.stack([decs[on[i]][key][:m, i] for i in range(len(on))], axis=1).reshape(m, len(on))
    out["draw_wire"] = decs[0]["draw_wire"][:m]
    bus_of = {j.name: on[i] for i, j in enumerate(profile.joints)}
    out["offsets"] = {s: decs[bus_of.get(s.split(".")[0], 0)]["offsets"][s] for s in decs[0]["offsets"]}
    out["offsets"]["sync.channel2"] = offset_stats(lag[:m])
    out["emcy"] = sorted(decs[0]["emcy"] + decs[1]["emcy"], key=lambda e: e["t_s"])
    for key in ("error_frames", "unknown_frames", "duplicates"):
        out[key] = decs[0][key] + decs[1][key]
    out["channels"] = {"syncs": [len(d["t_sync"]) for d in decs], "paired": m, "unpaired_from": unpaired}
    return out
