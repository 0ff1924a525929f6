"""The comfort limits of a task (the device profile's optional ``[task]`` table).

The drives' own limits (``velocity_limit_rad_s``, ``torque_limit_nm``, the position limits) say
what the machine may do; these say what a task may ask of a participant's arm.  The controller
checks a task against both before it starts (:mod:`coexos_id.control.task_check`).

Defaults (a profile without ``[task]`` gets them):

* ``speed_max_deg_s = 60``: the peak reference speed of any joint.  The paper's 15 deg/s mean
  elevation speed peaks at 28 deg/s on its minimum-jerk profile (1.875 x the mean); 60 deg/s
  is the peak of a 32 deg/s mean (the synthetic cohorts' 30 deg/s fits).  Slow passive stretch
  keeps the velocity-dependent stretch reflex (spasticity) quiet.
* ``acceleration_max_deg_s2 = 200``: the peak reference acceleration of any joint.  A
  minimum-jerk move peaks at 5.77 x mean speed^2 / amplitude: the paper's 0 -> 45 deg ramp at
  15 deg/s at 29 deg/s^2, a 45 deg move at 30 deg/s mean at 115 deg/s^2, a 20 deg move at that
  speed at 260 deg/s^2 (a jerk the participant feels).  200 deg/s^2 = 3.5 rad/s^2 on an arm of
  ~0.2 kg*m^2 about the shoulder is ~0.7 N*m of inertia torque, well inside the model's headroom.
* ``torque_fraction = 0.8``: the feed-forward the passive mode commands along the reference may
  use this fraction of ``torque_limit_nm``; the rest is headroom for tracking errors, the arm's
  inertia (the feed-forward is quasi-static) and model error.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class TaskProfile:
    speed_max_deg_s: float = 60.0
    acceleration_max_deg_s2: float = 200.0
    torque_fraction: float = 0.8


# key -> (type, lo, hi), as profile.py's other tables; every key is optional.
TASK_SCHEMA = {"speed_max_deg_s": ((int, float), 1.0, 360.0),
               "acceleration_max_deg_s2": ((int, float), 1.0, 5000.0),
               "torque_fraction": ((int, float), 0.1, 1.0)}
TASK_DEFAULTS = {f.name: f.default for f in dataclasses.fields(TaskProfile)}
