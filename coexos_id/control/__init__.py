"""Control of the real joints over CANopen CiA 402, with a safety layer and a simulated device.

Layers (each importable on its own and none imports JAX; building the native-engine plant
(``sim.plant.Plant``: its parameters) or an ``IdentifiedModel`` from a ``Params`` does, and ``session``
does for those; stepping the plant does not)::

    profile       device profile (TOML): bus, drives, safety limits, mode gains -- strictly checked
                  (task_limits: its [task] comfort table; bus_layout: one bus or two)
    schedule      the bus schedule per channel: wire time, feedback wait, margin
    cia402        object indices, PDO mapping, state machine helpers, unit conversions
    identified    the identified model as NumPy numbers and MJCF text (what the controller is built from)
    equilibrium   the relaxed arm's quasi-static equilibrium: the state the controller does not measure
    compensation  feed-forward torques from the identified model (Pinocchio + NumPy)
    modes         passive / transparent / assist-as-needed / resistance control laws
    safety        limits, slew rate, soft start, watchdogs, fault latching, e-stop input
    buslog        the BLF bus log and the bus wrapper that feeds it
    bus           CANopen master (canopen library on python-can; drive_config: the SDO configuration;
                  cycle: the SYNC count and feedback the master shares with the loop)
    runlog        the control log's columns and rows, its writer thread, the session's result
    loop          the control loop (no JAX, no file I/O; loopstate: its per-cycle state)
    task_check    may the device run a task's reference? walls, speed, acceleration, torque
    realtime      process settings of a real-time session (GIL switch interval, heap freeze, SCHED_FIFO)
    sim/          the simulated device: fault injection, plants, participant, emulated drives, the device,
                  its buses (virtual, socketcand hub and client), the device as a service (own process)
    canlog        CAN logs (BLF/ASC/candump) -> trial files (canlog_channels: a two-bus log, per channel)
    session       one controlled session end to end (files before and after the loop; session_buses:
                  opening its buses)
"""
