"""The model: MJCF names, parameter sets, anthropometry, the paper's kinematics, MJCF -> MuJoCo/MJX."""
