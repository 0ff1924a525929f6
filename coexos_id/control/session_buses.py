"""The python-can buses of a controlled session: one per channel of the profile's ``[bus] layout``.

``layout = "single"``: one bus, as it always was.  ``layout = "two"`` (``bus_layout``): two buses,
in the profile's channel order (the first carries the joints not in ``second_bus_joints``, the
draw-wire module and the e-stop node; the second ``second_bus_joints``):

- lock-step simulation (and the light plant): two in-process virtual channels, the simulated device
  on both;
- real-time simulation: the simulated device's own process serves each channel behind its own
  socketcand server on loopback (``sim.service.serve_sim_device``), the session opens a client on
  each;
- the device: ``SessionConfig.channel`` (``--channel``) names both interfaces, separated by a
  comma, in the profile's channel order (``can0,can1``).  A count unlike the layout's is refused
  (:func:`channel_names`) before anything is opened.
"""

from __future__ import annotations

import uuid

from coexos_id.control import bus_layout, realtime
from coexos_id.control.drive_config import MasterError
from coexos_id.control.profile import DeviceProfile


def _layout_text(profile: DeviceProfile) -> str:
    if bus_layout.n_buses(profile) == 1:
        return "one CAN channel, e.g. --channel can0"
    first = [profile.joints[i].name for i in bus_layout.bus_joints(profile, 0)]
    second = [profile.joints[i].name for i in bus_layout.bus_joints(profile, 1)]
    return (f"two CAN channels in the profile's order, separated by a comma, e.g. --channel can0,can1 (the "
            f"first: {', '.join(first)}, the draw-wire module and the e-stop node; the second: {', '.join(second)})")


def channel_names(channel: str, profile: DeviceProfile) -> list[str]:
    """The interface channel of each bus of the profile's layout from ``--channel`` (names separated
    by commas, in the profile's channel order).  Raises :class:`MasterError` naming the channels given
    and the layout when the count differs."""
    given = [c.strip() for c in str(channel).split(",")]
    want = bus_layout.n_buses(profile)
    if len(given) != want or not all(given) or len(set(given)) != len(given):
        what = f"{len(given)} channel{'s' if len(given) != 1 else ''}" if all(given) else "an empty channel name"
        if all(given) and len(set(given)) != len(given):
            what = "the same channel twice"
        raise MasterError(f"--channel {channel!r} names {what}, but {profile.path.name} has [bus] layout = "
                          f"{profile.bus.layout!r}: give {_layout_text(profile)}; nothing was opened")
    return given


def sim_channels(profile: DeviceProfile) -> list[str]:
    """Fresh in-process virtual channel names, one per bus of the layout."""
    tag = uuid.uuid4().hex[:8]
    return [f"coexos-sim-{tag}"] + [f"coexos-sim-{tag}-{b + 1}" for b in range(1, bus_layout.n_buses(profile))]


def open_buses(cfg, profile: DeviceProfile, spec, truth):
    """The master's python-can buses (one per channel) -> ``(buses, simulated device in this process,
    device's process)``: the simulated device in this process (lock-step, or the light plant), in its
    own (real time), or the real interfaces.  ``cfg``: the ``session.SessionConfig``.  Raises
    :class:`MasterError` naming the bus when one cannot be opened (the others are closed again).

    With ``rt_priority`` (real time) this thread turns ``SCHED_FIFO`` here: before the in-process
    device's threads start, after the device's own process is spawned (it sets its own once it is
    built), so every thread the session starts afterwards -- bus log, loop log, the bus's
    receive thread -- inherits it and none of them can hold the GIL while preempted."""
    prioritize = (lambda: realtime.set_fifo_priority(cfg.rt_priority)) if cfg.realtime and cfg.rt_priority \
        else (lambda: None)
    import can

    from coexos_id.control.sim.hub import SocketcandClient
    from coexos_id.control.sim.service import build_sim_device, spawn_sim_device, stop_child
    from coexos_id.control.sim.vbus import QuickVirtualBus
    device = child = None
    opened: list = []
    where = "the simulated device's bus"
    try:
        if cfg.sim and (not cfg.realtime or cfg.plant == "light"):
            # lock-step (or the light plant, cheap enough to share the process): virtual buses in this process
            channels = sim_channels(profile)
            prioritize()
            dev_buses = [QuickVirtualBus(c) for c in channels]
            device = build_sim_device(profile, dev_buses if len(dev_buses) > 1 else dev_buses[0], truth, spec,
                                      side=cfg.side, sex=cfg.sex, participant=cfg.participant, effort=cfg.effort,
                                      faults=cfg.faults, seed=cfg.seed, sync_time=not cfg.realtime, plant=cfg.plant,
                                      metrics=cfg.plant_metrics)
            device.start()
            return [QuickVirtualBus(c) for c in channels], device, None
        if cfg.sim:                                  # real time: device in its own process, loopback TCP
            child, ports, channels = spawn_sim_device(
                profile, spec, params_path=cfg.plant_params_path or cfg.params_path, participant=cfg.participant,
                effort=cfg.effort, faults=cfg.faults, side=cfg.side, sex=cfg.sex, seed=cfg.seed, plant=cfg.plant,
                rt_priority=cfg.rt_priority)
            prioritize()
            for port, channel in zip(ports, channels):
                opened.append(SocketcandClient("127.0.0.1", port, channel))
            return opened, None, child
        prioritize()
        for channel in channel_names(cfg.channel, profile):
            where = f"CAN interface {cfg.interface!r} channel {channel!r}"
            try:
                opened.append(can.Bus(interface=cfg.interface, channel=channel, bitrate=profile.bus.bitrate,
                                      **dict(cfg.bus_kwargs)))
            except (ValueError, TypeError) as e:   # bad arguments for that interface
                raise can.CanError(str(e)) from None
        return opened, None, None
    except (can.CanError, OSError, ImportError) as e:
        realtime.normal_priority()
        for bus in opened:
            bus.shutdown()
        if child is not None:
            stop_child(child)
        raise MasterError(f"cannot open {where}: {e}") from None
