"""The simulated device: five emulated CiA 402 drives (and the draw-wire module, and the e-stop
node) on a python-can bus, in front of the C-MuJoCo plant of exoskeleton + arm.

    faults   ``--fault KIND@T[:ARG][/DURATION]`` specs, SYNC time, the frame-losing/delaying bus
    plant    the C-MuJoCo plant (JAX for its jitted forces, imported when one is built), the light
             stand-in plant, the simulated participant's muscles
    drives   the emulated CANopen nodes: CiA 402 drives, CiA 401 draw-wire module
    device   all of it on one bus, advanced by SYNC
    hub      a socketcand server sharing the simulated bus with other processes over loopback

Importing any of these imports no JAX.
"""
