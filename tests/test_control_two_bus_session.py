"""Issue 22: a whole session on a two-bus profile (``[bus] layout = "two"``): ``run_session`` opens one
bus per channel, and the trial is decoded from the two-channel bus log, each channel against its own
SYNC (``canlog_channels``); ``--channel`` must name as many channels as the layout has.

Lock-step on in-process virtual channels: deterministic, no wall-clock bound.
"""

import dataclasses
import time

import can
import numpy as np
import pytest

from coexos_id.cli import main as cli
from coexos_id.control import canlog, cia402
from coexos_id.control.bus import MasterError
from coexos_id.control.profile import CONTROLLER_DIR, DEFAULT_PROFILE, load_profile
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.data import trialio
from coexos_id.experiments import protocol
from coexos_id.model import names

TWO_BUS = CONTROLLER_DIR / "coexos_two_bus.toml"
SPEC = protocol.experiment("IV", plane_deg=90.0)
PERIOD_S = 0.002


@pytest.fixture(scope="module")
def profiles():
    """The shipped two-bus profile at 500 Hz (the simulated plant steps 1 ms), loop SYNC (lock-step),
    short rest check and soft start; and the same on one bus."""
    p = load_profile(TWO_BUS, real_bus=False).with_sync_hz(1 / PERIOD_S)
    two = dataclasses.replace(p, bus=dataclasses.replace(p.bus, sync_source="loop"),
                              safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1))
    one = dataclasses.replace(two, bus=dataclasses.replace(two.bus, layout="single", second_bus_joints=()))
    return one, two


@pytest.fixture(scope="module")
def sessions(tmp_path_factory, profiles):
    out = tmp_path_factory.mktemp("two_bus_session")
    res = {}
    for name, prof in zip(("one", "two"), profiles):
        cfg = SessionConfig(params_path=None, mode="transparent", profile_path=prof, sim=True, realtime=False,
                            spec=SPEC, duration_s=0.2, out_dir=out / name)
        res[name] = run_session(cfg)
    return res


def _trial(res):
    return trialio.read_trial(res.out_dir / "trial.parquet")[0]


def test_two_bus_session_writes_the_trial_a_single_bus_gives(sessions, profiles):
    """The trial from the two-channel log: every joint's angle and torque each cycle, as the master
    saw them in that cycle (the control log), and the angles the single-bus session's trial has."""
    one, two = sessions["one"], sessions["two"]
    for r in (one, two):
        assert r.summary["safety_events"] == [] and r.run.run_cycles > 0 and "samples" in r.summary["trial"]
        assert (r.out_dir / "bus.blf").is_file()
    t1, t2 = _trial(one), _trial(two)
    assert set(t1) == set(t2) and len(t1[trialio.TIME]) == len(t2[trialio.TIME]) > 200
    np.testing.assert_array_equal(t1[trialio.TIME], t2[trialio.TIME])
    # one sample per cycle, no gaps: every SYNC of both channels paired, every sample a SYNC period
    rep = canlog.import_can_log(two.out_dir / "bus.blf", profiles[1], on_gap="truncate",
                                sync_period_s=PERIOD_S).report
    ch = rep["channels"]
    assert ch["syncs"][0] == ch["syncs"][1] == ch["paired"] == len(two.run.log) and ch["unpaired_from"] is None
    # every stream complete, the draw-wire module's too: the master waits for its TPDO as for the drives',
    # and logs each frame before it sees it (a loaded CI run, 2026-12-25, once found 3 of its samples
    # after the next SYNC in the log, when the loop waited for the drives' alone)
    assert rep["interpolated"] == {}
    assert rep["truncated_at_s"] is None
    np.testing.assert_allclose(np.diff(t2[trialio.TIME]), PERIOD_S, rtol=1e-9)
    # sample k is cycle first_sync_index + k: the master's feedback of that cycle, joint by joint
    cycles = two.run.column("cycle").astype(int)
    k = cycles - rep["first_sync_index"]
    inside = (k >= 0) & (k < len(t2[trialio.TIME])) & (two.run.column("fresh") == 1)
    assert inside.sum() > 200
    q, sensor = two.run.columns("q", "_rad"), two.run.columns("sensor", "_nm")
    for i, j in enumerate(profiles[1].joints):            # to the encoders' and sensors' resolution
        for col, mine, res in ((f"angle_{j.name}_rad", q, 2 * np.pi / j.encoder_counts_per_rev),
                               (f"torque_{j.name}_nm", sensor, j.sensor_nm_per_count)):
            assert np.isfinite(t2[col]).all()
            np.testing.assert_allclose(t2[col][k[inside]], mine[inside, i], rtol=0, atol=res / 2, err_msg=col)
        # the same session on one bus: the same angles (the lock-step plant is the same, cycle for cycle;
        # its torque sensors are not reproducible to the count across sessions around enabling)
        np.testing.assert_allclose(t2[f"angle_{j.name}_rad"], t1[f"angle_{j.name}_rad"], rtol=0,
                                   atol=np.pi / j.encoder_counts_per_rev)


def test_the_log_has_each_drive_on_its_channel(sessions):
    by_channel: dict = {}
    for m in can.BLFReader(str(sessions["two"].out_dir / "bus.blf")):
        by_channel.setdefault(m.channel, set()).add(m.arbitration_id)
    assert sorted(by_channel) == [0, 1]                   # BLF channels 1 and 2, as python-can reads them
    first, second = by_channel[0], by_channel[1]
    assert {0x181, 0x182, 0x18A, cia402.SYNC_COB_ID} <= first and not {0x183, 0x184, 0x185} & first
    assert {0x183, 0x184, 0x185, cia402.SYNC_COB_ID} <= second and not {0x181, 0x182, 0x18A} & second


def test_a_single_bus_log_decodes_as_before_and_layouts_are_not_mixed(sessions, profiles):
    one, two = profiles
    imp = canlog.import_can_log(sessions["one"].out_dir / "bus.blf", one, on_gap="truncate", sync_period_s=PERIOD_S)
    assert imp.report["channels"] is None and "sync.channel2" not in imp.report["time_offsets"]
    for k, v in _trial(sessions["one"]).items():
        np.testing.assert_array_equal(imp.columns[k], v)
    with pytest.raises(canlog.CanLogError, match=r"channel 0 carries the TPDOs of R1, R2 \(channel 1 of the \[bus\] "
                                                 r"layout = 'two' .* and of R3, R4, R5 \(channel 2\): not a log of"):
        canlog.import_can_log(sessions["one"].out_dir / "bus.blf", two)
    only_first = [m for m in can.BLFReader(str(sessions["two"].out_dir / "bus.blf")) if m.channel == 0]
    with pytest.raises(canlog.CanLogError, match=r"no channel of the log carries the TPDOs of R3, R4, R5 \(channel 2 "
                                                 r"of the \[bus\] layout = 'two'"):
        canlog.import_can_log(sessions["two"].out_dir / "bus.blf", two, messages=only_first)
    # read as one bus, a two-channel log would give two SYNC streams: refused
    with pytest.raises(canlog.CanLogError, match=r"SYNC frames on 2 channels \(0, 1\) but coexos_two_bus.toml has "
                                                 r"one bus"):
        canlog.import_can_log(sessions["two"].out_dir / "bus.blf", one)


def _retimed(path, lag_s):
    """The log's frames with time stamps of a real-time session: each channel's SYNC k at k periods,
    the second channel's cyclic task ``lag_s`` behind the first; every other frame 100 us after its
    channel's latest SYNC."""
    out, count = [], {}
    for m in can.BLFReader(str(path)):
        is_sync = m.arbitration_id == cia402.SYNC_COB_ID
        count[m.channel] = count.get(m.channel, 0) + is_sync
        t = 10.0 + (count[m.channel] - 1) * PERIOD_S + (lag_s if m.channel == 1 else 0.0) + (0 if is_sync else 1e-4)
        out.append(can.Message(timestamp=t, arbitration_id=m.arbitration_id, data=m.data, channel=m.channel,
                               is_rx=m.is_rx, dlc=m.dlc))
    return out


def test_syncs_pair_by_count_out_of_phase_and_a_lost_one_ends_the_trial(sessions, profiles):
    """Channel 2's SYNC 0.7 periods after channel 1's (closer in time to channel 1's next SYNC):
    paired by count all the same.  A SYNC missing on channel 2 shifts its count from there on: the
    trial is refused there (or, truncating, ends there), never decoded against the wrong cycle."""
    two = profiles[1]
    path = sessions["two"].out_dir / "bus.blf"
    msgs = _retimed(path, 0.7 * PERIOD_S)
    imp = canlog.import_can_log(path, two, messages=msgs, on_gap="truncate")
    ref = _trial(sessions["two"])
    assert imp.report["time_offsets"]["sync.channel2"]["median_s"] == pytest.approx(0.7 * PERIOD_S, abs=1e-9)
    for j in names.ACTIVE_JOINTS:
        np.testing.assert_array_equal(imp.columns[f"angle_{j}_rad"], ref[f"angle_{j}_rad"])
    syncs2 = [k for k, m in enumerate(msgs) if m.channel == 1 and m.arbitration_id == cia402.SYNC_COB_ID]
    lost = msgs[:syncs2[150]] + msgs[syncs2[150] + 1:]
    cut = canlog.import_can_log(path, two, messages=lost, on_gap="truncate")
    assert cut.report["channels"]["unpaired_from"] == 150
    assert cut.report["samples"] == 150 - cut.report["first_sync_index"]
    assert cut.report["truncated_reason"].startswith("SYNC 150: the channels' SYNCs no longer pair")
    with pytest.raises(canlog.CanLogError, match=r"from SYNC 150 \(t = .* s\) the two channels' SYNCs are of "
                                                 r"different cycles"):
        canlog.import_can_log(path, two, messages=lost)
    # one late SYNC on channel 2 (a pause of the sender) is not a lost one
    late = list(msgs)
    late[syncs2[150]].timestamp += 0.6 * PERIOD_S
    assert canlog.import_can_log(path, two, messages=late).report["channels"]["unpaired_from"] is None


class _NoBus:
    """Stands in for ``can.Bus``: records each channel opened; opens a virtual bus for the first,
    fails on the second."""

    def __init__(self):
        self.opened, self.buses, self.bus = [], [], can.Bus

    def __call__(self, interface, channel, **kw):
        self.opened.append(channel)
        if len(self.opened) > 1:
            raise can.CanError(f"no such device {channel}")
        self.buses.append(self.bus(interface="virtual", channel=f"nobus-{channel}"))
        return self.buses[-1]


def test_channel_count_unlike_the_layout_is_refused_before_anything_opens(tmp_path, capsys, monkeypatch):
    spy = _NoBus()
    monkeypatch.setattr(can, "Bus", spy)
    for profile, channel, layout in ((TWO_BUS, "can0", "'two'"), (DEFAULT_PROFILE, "can0,can1", "'single'")):
        out = tmp_path / f"o-{layout.strip(chr(39))}"
        argv = ["control", "--profile", str(profile), "--interface", "socketcan", "--channel", channel,
                "--out", str(out), "--duration", "1"]
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert f"--channel {channel!r} names" in err and f"[bus] layout = {layout}" in err and "can0,can1" in err
        assert "nothing was opened" in err and not out.exists()
    assert spy.opened == []


def test_two_channels_are_opened_in_the_profiles_order(tmp_path, monkeypatch):
    """``--channel can0,can1``: the first channel opened first; one that fails is named, and the
    other closed again."""
    spy = _NoBus()
    monkeypatch.setattr(can, "Bus", spy)
    cfg = SessionConfig(params_path=None, mode="transparent", profile_path=TWO_BUS, duration_s=0.2,
                        channel="can0,can1", realtime=False, spec=SPEC, out_dir=tmp_path / "o")
    with pytest.raises(MasterError, match="cannot open CAN interface 'socketcan' channel 'can1': no such device"):
        run_session(cfg)
    assert spy.opened == ["can0", "can1"] and spy.buses[0]._is_shutdown


def test_a_candump_log_of_both_interfaces_decodes_like_the_blf(sessions, profiles, tmp_path):
    """Channels are matched to buses by the drives' frames, not by number: a candump log names the
    interfaces (here can1 for the first bus, can0 for the second, to be sure)."""
    path = tmp_path / "two.log"
    w = can.CanutilsLogWriter(str(path))
    for m in can.BLFReader(str(sessions["two"].out_dir / "bus.blf")):
        m.channel = "can1" if m.channel == 0 else "can0"
        w.on_message_received(m)
    w.stop()
    imp = canlog.import_can_log(path, profiles[1], on_gap="truncate", sync_period_s=PERIOD_S)
    for k, v in _trial(sessions["two"]).items():
        np.testing.assert_allclose(imp.columns[k], v, rtol=0, atol=1e-12)


def test_a_slow_first_bus_reader_still_gives_every_cycle_its_draw_wire_sample(tmp_path, monkeypatch, profiles):
    """The master's first-bus receive thread held up 0.1 s on every 10th draw-wire TPDO, and the second
    bus's on every 10th TPDO2 of R5 on its way to the log (a loaded machine, made certain).  The loop
    waits for the draw-wire's TPDO as for the drives', and a frame is logged before the master sees it:
    no SYNC of the next cycle reaches the log before them, and the controller reads each cycle's own
    lengths."""
    from coexos_id.control import buslog

    draw_id = 0x180 + profiles[1].draw_wire.node_id
    inner_recv = buslog.LoggingBus._recv_internal

    seen = []

    def slow_recv(self, timeout):
        msg, filtered = inner_recv(self, timeout)
        if msg is not None and msg.arbitration_id == draw_id:
            seen.append(msg)
            if len(seen) % 10 == 0:
                time.sleep(0.1)                   # longer than a lock-step cycle takes, loaded or not
        return msg, filtered

    r5_tpdo2 = 0x280 + profiles[1].joints[4].node_id     # the last frame of a cycle on the second bus
    inner_tag, tagged = buslog.ChannelTag.on_message_received, []

    def slow_tag(self, msg):                      # R5's TPDO2 on its way to the log, as slowly
        if msg.arbitration_id == r5_tpdo2:
            tagged.append(msg)
            if len(tagged) % 10 == 5:
                time.sleep(0.1)
        inner_tag(self, msg)

    monkeypatch.setattr(buslog.LoggingBus, "_recv_internal", slow_recv)
    monkeypatch.setattr(buslog.ChannelTag, "on_message_received", slow_tag)
    cfg = SessionConfig(params_path=None, mode="transparent", profile_path=profiles[1], sim=True, realtime=False,
                        spec=SPEC, duration_s=0.1, out_dir=tmp_path / "slow")
    res = run_session(cfg)
    rep = canlog.import_can_log(res.out_dir / "bus.blf", profiles[1], on_gap="truncate",
                                sync_period_s=PERIOD_S).report
    assert rep["samples"] > 40 and rep["truncated_at_s"] is None and len(seen) >= rep["samples"]
    assert rep["interpolated"] == {}
    assert (res.run.column("fresh") == 1).all()
