"""The simulated device: five emulated CiA 402 drives (and the draw-wire module, and the e-stop
node) on a python-can bus, in front of the native-engine plant of exoskeleton + arm.

    faults       ``--fault KIND@T[:ARG][/DURATION]`` specs, SYNC time, the frame-losing/delaying bus
    plant        the native-engine plant (the C plugin ``coexos.physics`` stepped by ``mj_step``;
                 JAX only to write its parameters when one is built), the light stand-in plant
    participant  the strapping pose and the simulated participant's muscles
    drives       the emulated CANopen nodes: CiA 402 drives, CiA 401 draw-wire module
    device       all of it on one bus (or one per channel: [bus] layout = "two"), advanced by SYNC
    vbus         python-can's virtual bus without its per-frame deep copies
    hub          a socketcand server sharing the simulated bus with other processes over loopback,
                 and the client the controller opens on it
    service      the device built for a task, served in its own process, spawned by a session

Importing any of these imports no JAX.
"""
