"""The physics beyond the MJCF: force laws (NumPy and JAX), the MJX step and rollout, the C reference.

``forcelaws`` imports no JAX (the controller uses it); ``forces`` assembles the laws for one step
in JAX; ``sim`` runs it in MJX; ``reference`` runs the same step in C MuJoCo.
"""
