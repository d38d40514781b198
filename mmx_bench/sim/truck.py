"""The 1/6-scale truck: a kinematic bicycle (wheelbase 0.55 m, steering limited to +-30 deg) at the paper's
5 Hz, its sensor rig 0.35 m ahead of the rear axle, and the operator's pace. The recording
(``sim/driver.py``), the expert's foresight (``sim/route.py``) and closed-loop driving (``drive/``) move it
the same way.

Steering sign (docs/design.md section 1): +1 = maximal right. Yaw is counter-clockwise.
"""

from __future__ import annotations

import math

import numpy as np

HZ = 5.0
DT = 1.0 / HZ
WHEELBASE = 0.55  # m (a 1/6-scale pickup)
MAX_STEER = np.radians(30.0)
RIG_AHEAD = 0.35  # sensors sit this far ahead of the rear axle


def truck_step(bx: float, by: float, yaw: float, executed: float, speed: float) -> tuple[float, float, float]:
    """One 5 Hz step of the kinematic bicycle (4 sub-steps) under the executed command: the new rear axle
    (x, y) and yaw. The rig sits :data:`RIG_AHEAD` ahead of the axle (:func:`rig`)."""
    d_left = -min(max(executed, -1.0), 1.0) * MAX_STEER
    for _ in range(4):
        bx, by = bx + speed * DT / 4 * math.cos(yaw), by + speed * DT / 4 * math.sin(yaw)
        yaw += speed * DT / 4 * math.tan(d_left) / WHEELBASE
    return bx, by, yaw


def rig(bx: float, by: float, yaw: float) -> tuple[float, float]:
    """The sensors' position, :data:`RIG_AHEAD` ahead of the rear axle."""
    return bx + RIG_AHEAD * math.cos(yaw), by + RIG_AHEAD * math.sin(yaw)


MAX_PACE = 1.4  # m/s, the fastest operator's pace


def draw_pace(rng: np.random.Generator) -> float:
    """The operator's pace on a map (m/s), the first draw of its recording."""
    return float(rng.uniform(0.9, MAX_PACE))


def truck_speed(speed_map: float, u: float) -> float:
    """The operator's pace on a map, slower in turns (``u`` the current command)."""
    return speed_map * (1.0 - 0.35 * abs(u))
