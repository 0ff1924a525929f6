"""The simulated device as a service: built for a task, served in real time in a process of its own
(``coexos-id sim-device``), and started and stopped by a controlled session (``control --sim``).

Real time (``control --sim``): the device runs in a child process behind a socketcand server on
loopback (:mod:`.hub`; one per channel of a two-bus layout); the controller opens
:class:`hub.SocketcandClient` on it (on each).  Two processes,
two GILs: the emulated drives and the plant never hold up the control loop's thread, and on two
cores each process has one.  Lock-step (``--lockstep``) and the light stand-in plant keep the
device in the session's process on a virtual bus (``session``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time

from coexos_id.control import bus_layout, realtime
from coexos_id.control.bus import MasterError
from coexos_id.control.profile import DeviceProfile


def start_pose(spec):
    """The task's first reference pose (5,) [rad] (a paper trial's or a session trial's)."""
    from coexos_id.experiments import protocol
    return protocol.reference(spec, 0.01)[0][0]


def spec_json(spec) -> str:
    """The task as JSON for the device's own process: a ``protocol.TrialSpec``'s fields, or a session
    trial as a one-trial session document (``session_plan.session_document``)."""
    from coexos_id.experiments import protocol, session_plan
    if isinstance(spec, protocol.TrialSpec):
        return json.dumps(dataclasses.asdict(spec))
    return json.dumps(session_plan.session_document(session_plan.Session((spec,))))


def spec_from_json(text: str):
    """:func:`spec_json`'s task back (``ValueError`` naming the problem if it is not one)."""
    from coexos_id.experiments import protocol, session_plan
    d = json.loads(text)
    if isinstance(d, dict) and "trial" in d:
        return session_plan.parse_session(d, "--spec-json").trials[0]
    d["locked"], d["strapped"] = tuple(d["locked"]), tuple(d["strapped"])
    return protocol.TrialSpec(**d)


def build_sim_device(profile: DeviceProfile, bus, p, spec, *, side="right", sex="male", participant="relaxed",
                     effort=1.0, faults=(), seed=0, metrics=False, sync_time=False, plant="mujoco"):
    """The simulated device (plant + drives) on ``bus`` for parameters ``p`` and task ``spec``.

    ``plant="light"``: the cheap stand-in plant (timing the controller, no physics).  ``metrics``:
    record the tissue's load on the drives every SYNC (``SimDevice.arrays()["interaction"]``)."""
    from coexos_id.control.sim.device import SimDevice
    from coexos_id.control.sim.plant import LightPlant, Plant
    if plant == "light":
        return SimDevice(profile, bus, LightPlant(start_pose(spec), seed=seed), faults=faults, seed=seed,
                         sync_time=sync_time)
    from coexos_id import jaxsetup
    jaxsetup.configure(x64=True)                 # the parameters in float64 (the plant steps in NumPy/C)
    plant = Plant(p, spec.condition(), spec, participant=participant, effort=effort, side=side, sex=sex, seed=seed,
                  metrics=metrics)
    return SimDevice(profile, bus, plant, faults=faults, seed=seed, sync_time=sync_time)


def spawn_sim_device(profile: DeviceProfile, spec, *, params_path=None, participant="relaxed", effort=1.0,
                     faults=(), side="right", sex="male", seed=0, plant="mujoco", rt_priority: int | None = None,
                     timeout_s: float = 180.0):
    """Start ``coexos-id sim-device`` in a child process on free loopback ports; returns
    ``(process, ports, channels)`` (one per channel of the profile's layout) once it listens on all.
    ``params_path``: the plant's parameters."""
    import subprocess
    channel = "coexos-sim"
    cmd = [sys.executable, "-m", "coexos_id.cli", "sim-device", "--port", "0", "--channel", channel,
           "--profile", str(profile.path), "--sync-hz", repr(profile.bus.sync_hz),
           "--spec-json", spec_json(spec), "--participant", participant,
           "--effort", repr(effort), "--side", side, "--sex", sex, "--seed", str(seed), "--plant", plant]
    if params_path:
        cmd += ["--params", str(params_path)]
    if rt_priority:
        cmd += ["--rt-priority", str(rt_priority)]
    for f in faults:
        if f.kind not in ("bus_off",):
            cmd += ["--fault", f.text]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
    t_end = time.time() + timeout_s
    ports, channels = [], []
    while time.time() < t_end:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("listening "):          # "listening 127.0.0.1:PORT channel NAME ..."
            ports.append(int(line.split()[1].rsplit(":", 1)[1]))
            channels.append(line.split()[3])
            if len(ports) == bus_layout.n_buses(profile):
                return proc, ports, channels
    stop_child(proc)
    raise MasterError(f"the simulated device did not start (exit code {proc.poll()}); run `coexos-id sim-device` "
                      f"alone to see why")


def stop_child(proc) -> None:
    """End the simulated device we started (closing its stdin asks it to stop; then terminate)."""
    try:
        if proc.stdin:
            proc.stdin.close()
        proc.wait(timeout=5)
    except Exception:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except Exception:
            proc.kill()


def serve_sim_device(profile: DeviceProfile, p, spec, *, port: int = 29536, channel: str = "coexos-sim",
                     participant="relaxed", effort=1.0, faults=(), side="right", sex="male", seed=0,
                     duration_s: float | None = None, stop_on_stdin_eof: bool = False, out=sys.stdout,
                     plant: str = "mujoco", rt_priority: int | None = None):
    """Run the simulated device in real time behind a socketcand server on 127.0.0.1:``port``
    until ``duration_s``, Ctrl-C, or (``stop_on_stdin_eof``) the parent closing our stdin.
    ``rt_priority``: ``SCHED_FIFO`` for the device's threads (:func:`realtime.set_fifo_priority`).
    A two-bus layout (``bus_layout``) is served as two channels, ``channel`` and ``channel-2``, each
    behind its own server (the second on ``port + 1``, or any free port with ``port = 0``); one
    ``listening`` line per channel, in the profile's channel order."""
    from coexos_id.control.sim.hub import SocketcandHub
    from coexos_id.control.sim.vbus import QuickVirtualBus
    realtime.configure_threads()
    channels = [channel] + [f"{channel}-{b + 1}" for b in range(1, bus_layout.n_buses(profile))]
    buses = [QuickVirtualBus(c) for c in channels]
    device = build_sim_device(profile, buses if len(buses) > 1 else buses[0], p, spec, side=side, sex=sex,
                              participant=participant, effort=effort, faults=faults, seed=seed, sync_time=False,
                              metrics=False, plant=plant)
    if rt_priority:
        realtime.set_fifo_priority(rt_priority)  # before the hub's and the device's threads start
    hubs = []
    try:
        for b, c in enumerate(channels):
            hubs.append(SocketcandHub(c, port + b if port else 0))
    except BaseException:
        for h in hubs:
            h.close()
        raise
    realtime.freeze_heap()
    device.start()
    for h in hubs:
        print(f"listening 127.0.0.1:{h.port} channel {h.channel} (python-can interface socketcand)", file=out,
              flush=True)
    done = threading.Event()
    if stop_on_stdin_eof:
        def watch():
            try:
                sys.stdin.read()
            finally:
                done.set()
        threading.Thread(target=watch, daemon=True).start()
    try:
        done.wait(duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        device.stop()
        for h in hubs:
            h.close()
    return device
