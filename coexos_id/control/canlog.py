"""CAN-log importer: python-can logs (BLF, ASC, candump ``-l``) -> trial columns (``trialio``).

Decoding goes through the device profile's CiA 402 PDO mapping (``cia402``): every SYNC frame
starts a sample; the synchronous TPDOs that follow it (statusword + torque actual, position +
velocity actual, the draw-wire module's analogue inputs) carry what the drives sampled *at that
SYNC* (CiA 301 synchronous transmission), so a sample's time is its SYNC's time stamp -- not the
reception time of each frame, which lags by the bus arbitration and the nodes' response times.

That lag is what the importer reports as the **time offset between streams**: per stream (each
drive's TPDO1/TPDO2, the draw-wire TPDO, the controller's RPDOs) the reception delay after the
SYNC (median, 95th percentile, maximum).  A logger that time-stamps frames on reception and a
data set that uses those stamps would be biased by exactly these offsets; the trial uses the SYNC
time and stores the offsets in its metadata.  Gaps (a TPDO missing after a SYNC) of up to
``max_gap_samples`` are interpolated linearly; longer ones are an error naming the stream and the
time, or -- ``on_gap="truncate"`` -- end the trial before them.

A profile with ``[bus] layout = "two"`` decodes each channel of the log against its own SYNC and
pairs the channels' SYNCs by count (``canlog_channels``: what that assumes, and what is checked).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import can
import numpy as np

from coexos_id.control import bus_layout, cia402
from coexos_id.control.canlog_channels import ChannelError, CobIds, merge_channels, offset_stats, split_channels
from coexos_id.control.profile import DeviceProfile
from coexos_id.data import trialio

LOG_SUFFIXES = (".blf", ".asc", ".log", ".csv", ".trc")


class CanLogError(ValueError):
    """A CAN log that cannot be turned into a trial; the message names the file, stream and time."""


@dataclasses.dataclass
class CanImport:
    columns: dict[str, np.ndarray]
    meta: dict
    report: dict

    def lines(self) -> list[str]:
        r = self.report
        out = [f"{r['samples']} samples at {r['sample_rate_hz']:.1f} Hz ({r['duration_s']:.2f} s), "
               f"SYNC period jitter {r['sync_jitter_us']:.1f} us rms"]
        for name, s in r["time_offsets"].items():
            out.append(f"  {name:<16} offset after SYNC: min {s['min_s'] * 1e6:8.1f} us, p5 {s['p05_s'] * 1e6:8.1f} us, "
                       f"median {s['median_s'] * 1e6:8.1f} us, p95 {s['p95_s'] * 1e6:8.1f} us, max {s['max_s'] * 1e6:8.1f} us "
                       f"({s['frames']} frames)")
        for key in ("interpolated", "emcy", "error_frames", "unknown_frames", "duplicates", "channels"):
            if r.get(key):
                out.append(f"  {key.replace('_', ' ')}: {r[key]}")
        if r.get("incomplete_log"):
            out.append(f"  incomplete log, imported the readable part (--partial): {r['incomplete_log']}")
        if r.get("truncated_at_s") is not None:
            out.append(f"  truncated at t = {r['truncated_at_s']:.3f} s ({r['truncated_reason']})")
        return out


@dataclasses.dataclass
class LogScan:
    """The frames a log reader gave, and why the log is incomplete (cut short or damaged), if it is."""
    messages: list
    problem: str | None = None

    def refusal(self, path: Path) -> str:
        """The error of an incomplete log: why, what could be read, what to do."""
        n, what = len(self.messages), "no frame could be read; import a complete copy of the log"
        if n:
            syncs = sum(1 for m in self.messages if m.arbitration_id == cia402.SYNC_COB_ID and not m.is_error_frame)
            span = float(self.messages[-1].timestamp) - float(self.messages[0].timestamp)
            what = (f"{n} frames ({syncs} SYNC) over {span:.3f} s could be read; pass --partial to import the "
                    f"readable part, or import a complete copy of the log")
        return f"{path}: incomplete CAN log: {self.problem}; nothing was written; {what}"


def scan_log(path: str | Path) -> LogScan:
    """Every frame python-can's reader gives for ``path``, and whether the log is complete: the reader
    raising (damage), a BLF whose size differs from its header's, a text log whose last line has no
    end of line or an ASC log without its ``End TriggerBlock`` (cut short) make it incomplete."""
    path = Path(path)
    if path.suffix.lower() not in LOG_SUFFIXES:
        raise CanLogError(f"{path}: unknown log format {path.suffix!r}; use one of {', '.join(LOG_SUFFIXES)} "
                          f"(.log = candump -l)")
    if not path.is_file():
        raise CanLogError(f"{path}: no such CAN log")
    msgs, damage, reader = [], None, None
    try:
        reader = can.LogReader(str(path))
        with reader:
            for m in reader:
                msgs.append(m)
    except Exception as e:               # the readers raise many kinds on corrupt input
        damage = f"damaged after frame {len(msgs)} ({type(e).__name__}: {e})"
    cut = _cut_short(path, reader) if reader is not None else None
    if damage and not msgs and not cut:
        raise CanLogError(f"{path}: not a readable {path.suffix} CAN log ({damage.split(' (', 1)[1]}") from None
    if cut and not damage and path.suffix.lower() != ".blf":
        msgs = msgs[:-1]                 # from the cut last line: its values may be wrong
    return LogScan(msgs, cut or damage)


def _cut_short(path: Path, reader) -> str | None:
    """Why a log is shorter than it was written (or its writer never finished it), or None."""
    size = path.stat().st_size
    if isinstance(reader, can.BLFReader):
        told, objects = int(reader.file_size), reader.object_count
        if told == 144 and objects == 0 and size > told:
            return "its header was never completed (the logger did not close the file: killed, or still writing)"
        if told and size != told:
            return (f"cut short: the file has {size} bytes, its header says {told} ({objects} objects)" if size < told
                    else f"{size - told} bytes after the end its header gives ({told} bytes, {objects} objects)")
        return None
    with open(path, "rb") as f:
        head = f.read(65536).lower()
        f.seek(max(size - 4096, 0))
        tail = f.read()
    if size and not tail.endswith(b"\n"):
        return "cut short: its last line has no end of line"
    last = (tail.strip().splitlines() or [b""])[-1].strip().lower()
    if path.suffix.lower() == ".asc" and b"begin triggerblock" in head and not last.startswith(b"end triggerblock"):
        return "cut short: no 'End TriggerBlock' after the last frame"
    return None


def read_log(path: str | Path, *, partial: bool = False) -> list:
    """The messages of a log, in file order; an incomplete one (:func:`scan_log`) is refused unless ``partial``."""
    got = scan_log(path)
    if got.problem and not partial:
        raise CanLogError(got.refusal(Path(path)))
    return got.messages


def decode(messages, profile: DeviceProfile, *, source: str = "log") -> dict:
    """Per-SYNC arrays of the drives' raw feedback and the reception offsets of every stream."""
    joints = profile.joints
    ids = CobIds.of(profile)
    t_sync: list[float] = []
    rows: list[dict] = []
    lat = {f"{j.name}.tpdo1": [] for j in joints} | {f"{j.name}.tpdo2": [] for j in joints}
    lat |= {f"{j.name}.rpdo1": [] for j in joints}
    if ids.draw_wire is not None:
        lat["draw_wire.tpdo1"] = []
    emcy, errors, unknown, duplicates = [], 0, 0, 0
    cur = None
    for m in messages:
        if m.is_error_frame:
            errors += 1
            continue
        if m.is_remote_frame:
            continue
        cid, data, t = m.arbitration_id, bytes(m.data), float(m.timestamp)
        if cid == cia402.SYNC_COB_ID:
            t_sync.append(t)
            cur = {}
            rows.append(cur)
            continue
        if cid not in ids.known:
            unknown += 1
            continue
        if cid in ids.emcy and len(data) >= 3:
            code = int.from_bytes(data[:2], "little")
            if code & 0xFF00:
                emcy.append({"t_s": t, "joint": ids.emcy[cid], "code": f"0x{code:04X}"})
            continue
        pdo = ids.pdo(cid, data) if cur is not None else None
        if pdo is None:
            continue
        key, i, val = pdo
        if (key, i) in cur:
            duplicates += 1
            continue
        cur[(key, i)] = val
        lat["draw_wire.tpdo1" if key == "dw" else f"{joints[i].name}.{key}"].append(t - t_sync[-1])
    if len(t_sync) < 3:
        raise CanLogError(f"{source}: {len(t_sync)} SYNC frames (COB-ID 0x080); a trial needs the synchronous "
                          f"PDO traffic of a control session")
    out = _per_sync(rows, np.asarray(t_sync))
    out["offsets"] = {s: offset_stats(v) for s, v in lat.items()}
    out["emcy"], out["error_frames"], out["unknown_frames"], out["duplicates"] = emcy, errors, unknown, duplicates
    return out


def decode_layout(messages, profile: DeviceProfile, *, source: str = "log", timed: bool = True) -> dict:
    """:func:`decode` of a log of the profile's layout: one bus as it is (refused if SYNCs come on
    several channels); two buses each channel against its own SYNC, paired per cycle
    (``canlog_channels``, which says what is assumed; ``timed``: the stamps are the bus's, so pairs
    of SYNCs of different cycles are looked for)."""
    if bus_layout.n_buses(profile) == 1:
        if len(chans := {m.channel for m in messages if m.arbitration_id == cia402.SYNC_COB_ID}) > 1:
            raise CanLogError(f"{source}: SYNC frames on {len(chans)} channels ({', '.join(map(repr, chans))}) but "
                              f"{profile.path.name} has one bus; decode it with the profile of its layout")
        return decode(messages, profile, source=source)
    try:
        parts, channels = split_channels(messages, profile)
    except ChannelError as e:
        raise CanLogError(f"{source}: {e}") from None
    decs = [decode(m, profile, source=f"{source} (channel {channels[b]!r}, bus {b + 1})") for b, m in enumerate(parts)]
    return merge_channels(decs, profile, check_pairs=timed)


def _per_sync(rows: list[dict], t_sync: np.ndarray) -> dict:
    """The PDO values of each SYNC's row as arrays (NaN where a frame is missing)."""
    n = len(t_sync)
    out = {"t_sync": t_sync, "statusword": np.full((n, 5), np.nan), "torque_pm": np.full((n, 5), np.nan),
           "position": np.full((n, 5), np.nan), "velocity": np.full((n, 5), np.nan),
           "controlword": np.full((n, 5), np.nan), "target_pm": np.full((n, 5), np.nan),
           "draw_wire": np.full((n, 3), np.nan)}
    for k, r in enumerate(rows):
        for (key, i), val in r.items():
            if key == "tpdo1":
                out["statusword"][k, i], out["torque_pm"][k, i] = val
            elif key == "tpdo2":
                out["position"][k, i], out["velocity"][k, i] = val
            elif key == "rpdo1":
                out["controlword"][k, i], out["target_pm"][k, i] = val
            else:
                out["draw_wire"][k] = val
    return out


def _fill_gaps(x: np.ndarray, t: np.ndarray, max_gap: int, stream: str):
    """Linear interpolation over NaN runs of at most ``max_gap`` samples.

    Returns ``(filled, n_interpolated, index of the first longer gap or None)``."""
    x, bad = x.copy(), ~np.isfinite(x)
    if not bad.any():
        return x, 0, None
    idx, good = np.flatnonzero(bad), np.flatnonzero(~bad)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    first_long, filled = None, 0
    for run in runs:
        inside = run[0] > 0 and run[-1] < len(x) - 1
        if len(run) <= max_gap and inside:
            x[run] = np.interp(t[run], t[good], x[good])
            filled += len(run)
        elif first_long is None or run[0] < first_long:
            first_long = int(run[0])
    return x, filled, first_long


def import_can_log(path: str | Path, profile: DeviceProfile, *, max_gap_samples: int = 5, on_gap: str = "error",
                   passive_locked: bool = False, meta: dict | None = None, messages=None,
                   sync_period_s: float | None = None, partial: bool = False) -> CanImport:
    """Decode a CAN log into trial columns and metadata (see the module docstring).

    ``passive_locked``: the passive joints were locked, so d1-d3 are zero when the log has no
    draw-wire frames.  ``messages``: already-read messages (skips reading ``path``).
    ``sync_period_s``: time samples as SYNC count x period instead of the SYNC time stamps -- for
    logs of the lock-step simulation, whose frames carry wall-clock stamps of a simulation that
    does not run in real time.  ``partial``: import the readable part of a log that is cut short or
    damaged (:func:`scan_log`) instead of refusing it; the report's ``incomplete_log`` says why.
    """
    if on_gap not in ("error", "truncate"):
        raise ValueError("on_gap must be 'error' or 'truncate'")
    path = Path(path)
    on_node = [j.name for j in profile.joints if j.torque_sensor == "node"]
    if on_node:                                 # TPDO1 carries 0x6077 for them, not the sensor
        raise CanLogError(f"{path}: {', '.join(on_node)} read their torque sensor from a separate node's PDO "
                          f"(torque_sensor = 'node' in {profile.path}); importing such a log is not supported yet")
    got = scan_log(path) if messages is None else LogScan(list(messages))
    if got.problem and not partial:
        raise CanLogError(got.refusal(path))
    dec = decode_layout(got.messages, profile, source=str(path), timed=sync_period_s is None)
    lo, hi = _complete_span(dec, profile, path)
    t_first = float(dec["t_sync"][lo])
    t = dec["t_sync"][lo:hi] - t_first         # relative first: epoch stamps carry only ~0.2 us
    if sync_period_s is not None:
        t = sync_period_s * np.arange(hi - lo, dtype=float)
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise CanLogError(f"{path}: SYNC time stamps not increasing at sample {k + lo} (t = {t[k]:.6f} s); "
                          f"the log is not in time order")
    streams, have_dw = _streams(dec, profile, lo, hi, passive_locked, path)
    cols, interpolated, cut, cut_reason = _filled(streams, t, max_gap_samples, on_gap, path)
    if cut is None and (unpaired := (dec.get("channels") or {}).get("unpaired_from")) is not None:
        if on_gap == "error":
            raise CanLogError(f"{path}: from SYNC {unpaired} (t = {t[-1]:.4f} s) the two channels' SYNCs are of "
                              f"different cycles (a SYNC missing on one); pass --truncate to end the trial before it")
        cut, cut_reason = len(t), f"SYNC {unpaired}: the channels' SYNCs no longer pair (one lost)"
    if cut is not None:
        if cut < 2:
            raise CanLogError(f"{path}: the first samples already have a gap ({cut_reason}); nothing to import")
        cols = {k: v[:cut] for k, v in cols.items()}
        t = t[:cut]
    cols[trialio.TIME] = t - t[0]
    dt = np.diff(t)
    rate = 1.0 / float(np.median(dt))
    offsets = {k: v for k, v in dec["offsets"].items() if v["frames"]}
    report = {"samples": int(len(t)), "sample_rate_hz": rate, "duration_s": float(t[-1] - t[0]),
              "sync_jitter_us": float(np.std(dt) * 1e6), "sync_period_max_s": float(dt.max()),
              "time_offsets": offsets, "interpolated": interpolated, "emcy": dec["emcy"],
              "error_frames": dec["error_frames"], "unknown_frames": dec["unknown_frames"],
              "duplicates": dec["duplicates"], "truncated_at_s": None if cut is None else float(t[-1] - t[0]),
              "truncated_reason": cut_reason, "first_sample_epoch_s": t_first,
              "first_sync_index": lo, "incomplete_log": got.problem, "channels": dec.get("channels")}
    m = {"source": "coexos-id import-can", "can_log": str(path), "profile": str(profile.path),
         "sample_rate_hz": rate, "time_base": ("SYNC count x period (lock-step simulation)" if sync_period_s else
                                               "SYNC time stamps (CiA 301 synchronous PDOs sample at SYNC)"),
         "time_offsets_s": {k: v["median_s"] for k, v in offsets.items()}, "can_import": report,
         "d_source": "draw-wire" if have_dw else "passive joints locked (d = 0)"}
    m.update(meta or {})
    return CanImport(cols, m, report)


def _complete_span(dec: dict, profile: DeviceProfile, path: Path) -> tuple[int, int]:
    """SYNC rows ``[lo, hi)`` where every drive sends feedback (NMT OPERATIONAL), and the draw-wire
    module too if it ever does (it becomes OPERATIONAL on its own NMT command, a few SYNCs later)."""
    complete = np.isfinite(dec["position"]).all(axis=1) & np.isfinite(dec["torque_pm"]).all(axis=1)
    if not complete.any():
        raise CanLogError(f"{path}: no SYNC is followed by the TPDOs of all five drives (node ids "
                          f"{[x.node_id for x in profile.joints]}); is this a log of a session with this profile "
                          f"({profile.path})?")
    if profile.draw_wire is not None:
        with_dw = complete & np.isfinite(dec["draw_wire"]).all(axis=1)
        if with_dw.any():
            complete = with_dw
    return int(np.argmax(complete)), len(complete) - int(np.argmax(complete[::-1]))


def _streams(dec: dict, profile: DeviceProfile, lo: int, hi: int, passive_locked: bool, path: Path):
    """``({trial column: (values in SI, stream name)}, have draw-wire)`` of the rows ``[lo, hi)``."""
    j = profile.joints
    cpr = np.array([x.encoder_counts_per_rev for x in j], float)
    dirn = np.array([x.direction for x in j], float)
    zero = np.array([x.zero_offset_counts for x in j], float)
    streams = {}
    for i, jp in enumerate(j):
        streams[f"angle_{jp.name}_rad"] = (cia402.counts_to_rad(dec["position"][lo:hi, i], cpr[i], dirn[i], zero[i]),
                                           f"{jp.name}.tpdo2")
        streams[f"torque_{jp.name}_nm"] = (dec["torque_pm"][lo:hi, i] * jp.sensor_nm_per_count,
                                           f"{jp.name}.tpdo1")
    have_dw = profile.draw_wire is not None and np.isfinite(dec["draw_wire"][lo:hi]).any()
    if have_dw:
        for k, c in enumerate(cia402.DRAW_WIRE_CHANNELS):
            streams[c] = (dec["draw_wire"][lo:hi, k] * profile.draw_wire.m_per_count, "draw_wire.tpdo1")
    elif passive_locked:
        for c in cia402.DRAW_WIRE_CHANNELS:
            streams[c] = (np.zeros(hi - lo), None)
    else:
        raise CanLogError(f"{path}: no draw-wire frames (d1-d3, COB-ID "
                          f"{'0x%X' % (0x180 + profile.draw_wire.node_id) if profile.draw_wire else 'none in the profile'}); "
                          f"the trial format needs d1_m..d3_m: pass --passive-locked if P1-P3 were locked (d = 0)")
    return streams, have_dw


def _filled(streams: dict, t: np.ndarray, max_gap_samples: int, on_gap: str, path: Path):
    """Short gaps interpolated; a longer one refused (``on_gap="error"``) or where the trial ends.
    Returns ``(columns, interpolated samples by stream, cut index or None, why)``."""
    cols, interpolated, cut, cut_reason = {}, {}, None, None
    for name, (x, stream) in streams.items():
        filled, nf, first_long = _fill_gaps(x, t, max_gap_samples, stream or name)
        if nf:
            interpolated[stream or name] = interpolated.get(stream or name, 0) + nf
        if first_long is not None:
            if on_gap == "error":
                raise CanLogError(f"{path}: stream {stream} ({name}) has a gap of more than {max_gap_samples} "
                                  f"samples at t = {t[first_long] - t[0]:.4f} s (sample {first_long}); "
                                  f"increase --max-gap or pass --truncate to end the trial before it")
            if cut is None or first_long < cut:
                cut, cut_reason = first_long, f"gap in {stream}"
        cols[name] = filled
    return cols, interpolated, cut, cut_reason


def write_trial_from_log(log_path, profile, out, *, overwrite: bool = False, **kw) -> CanImport:
    """:func:`import_can_log` (keywords ``partial``, ``on_gap``, ...) and ``trialio.write_trial`` in one step."""
    imp = import_can_log(log_path, profile, **kw)
    trialio.write_trial(out, imp.columns, imp.meta, overwrite=overwrite)
    return imp
