"""The real-time simulation path (``control --sim`` without ``--lockstep``): the socketcand hub and
client between the processes, the real-time process settings, and one short session against the
simulated device in its own process.  Nothing here depends on how fast the machine is: the session
runs with its timing watchdogs opened, and only counts of cycles and frames are checked (the
deadline figures are benchmarks/controller_loop's)."""

import dataclasses
import gc
import time

import can
import pytest

from coexos_id.cli import main as cli
from coexos_id.control import realtime
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.session import SessionConfig, run_session
from coexos_id.control.sim.hub import SocketcandClient, SocketcandHub
from coexos_id.control.sim.vbus import QuickVirtualBus
from coexos_id.experiments import protocol


def _recv(bus, n, timeout_s=5.0):
    out, t_end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        msg = bus.recv(0.1)
        if msg is not None:
            out.append(msg)
    return out


def test_socketcand_hub_and_clients_exchange_frames(tmp_path):
    """Frames of the simulated nodes reach our client and python-can's socketcand client alike
    (standard and extended ids, 0-8 bytes, many per TCP read); frames the clients send reach the
    nodes' bus, one by one and batched."""
    channel = f"hub-{tmp_path.name}"
    hub = SocketcandHub(channel, 0)
    node_bus = QuickVirtualBus(channel)
    ours = SocketcandClient("127.0.0.1", hub.port, channel)
    theirs = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel=channel)
    try:
        time.sleep(0.2)                          # the hub adds a client 50 ms after its rawmode
        sent = [can.Message(arbitration_id=0x180 + k, data=bytes(range(k % 9)), is_extended_id=False)
                for k in range(40)] + [can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02", is_extended_id=True)]
        node_bus.send_many(sent)
        for client in (ours, theirs):
            got = _recv(client, len(sent))
            assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == \
                   [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in sent]
        rpdos = [can.Message(arbitration_id=0x200 + k, data=bytes([k, 0, 0x10, 0]), is_extended_id=False)
                 for k in range(1, 6)]
        ours.send(rpdos[0])
        ours.send_many(rpdos[1:])
        got = _recv(node_bus, 5)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in rpdos]
        assert len(_recv(theirs, 5)) == 5           # the other client sees them too
    finally:
        for bus in (ours, theirs, node_bus):
            bus.shutdown()
        hub.close()


def test_realtime_process_settings():
    realtime.freeze_heap()
    try:
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
    for bad in (0, 100):
        with pytest.raises(ValueError, match="1-99"):
            realtime.check_fifo_priority(bad)


def test_cli_refuses_a_bad_rt_priority(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["control", "--sim", "--rt-priority", "0"]) == 2
    err = capsys.readouterr().err
    assert "--rt-priority must be 1-99" in err and "Traceback" not in err


def test_realtime_session_against_the_device_in_its_own_process(tmp_path):
    """``run_session(sim=True, realtime=True)``: the native-plant device spawned as ``coexos-id
    sim-device`` on a loopback port, the controller on our socketcand client, every cycle of the
    run phase done and every SYNC answered (in the bus log)."""
    p = load_profile(DEFAULT_PROFILE, real_bus=False)
    wide = dataclasses.replace(   # timing watchdogs off: the test must pass however busy the machine is
        p, safety=dataclasses.replace(p.safety, rest_check_s=0.1, soft_start_s=0.1, stale_feedback_cycles=100_000),
        bus=dataclasses.replace(p.bus, heartbeat_timeout_ms=5000, drive_consumer_timeout_ms=5000),
        estop=dataclasses.replace(p.estop, timeout_ms=5000))
    spec = protocol.experiment("IV", plane_deg=90.0)
    res = run_session(SessionConfig(params_path=None, mode="passive", profile_path=wide, sim=True, realtime=True,
                                    spec=spec, duration_s=0.3, out_dir=tmp_path / "s"))
    r = res.run
    assert res.summary["safety_events"] == [] and res.summary["close_problems"] == []
    assert r.run_cycles == int(round(0.3 / wide.bus.period_s))
    assert res.device is None                    # it ran in the child process
    # every SYNC answered by every drive's two TPDOs (whenever they came: only the last SYNCs' answers
    # may still be on their way when the session closes the bus)
    ids = [m.arbitration_id for m in can.BLFReader(str(res.out_dir / "bus.blf")) if not m.is_error_frame]
    n_sync = ids.count(0x080)
    assert n_sync == len(r.column("cycle"))
    for node in range(1, 6):
        assert n_sync - 3 <= ids.count(0x180 + node) <= n_sync and n_sync - 3 <= ids.count(0x280 + node) <= n_sync
