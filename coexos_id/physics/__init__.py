"""The physics beyond the MJCF: force laws (NumPy and JAX), the MJX step and rollout, the C engines.

``forcelaws`` imports no JAX (the controller uses it); ``forces`` assembles the laws for one step
in JAX; ``sim`` runs it in MJX; ``reference`` runs the same step in C MuJoCo with the forces called
from Python; ``native/`` is the same physics as a MuJoCo engine plugin in C (``mujoco.rollout`` at
C speed; parity with both in ``tests/test_native.py``).
"""
