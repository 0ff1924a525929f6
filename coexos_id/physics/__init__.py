"""The physics beyond the MJCF: force laws (NumPy and JAX), two engines, one interface.

``forcelaws`` imports no JAX (the controller uses it); ``forces`` assembles the laws for one step
in JAX; ``sim`` runs it in MJX; ``native/`` is the same physics as a MuJoCo engine plugin in C
(``mujoco.rollout`` at C speed); ``backend`` is the one interface to both (``native`` the default
on a CPU).  Parity: ``tests/test_native.py`` (native against C MuJoCo stepped with the JAX law),
``tests/test_parity.py`` (native against MJX).
"""
