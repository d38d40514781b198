"""The expert's reference path on a map and its steering demand: pure pursuit on the centre line shifted
sideways to pass obstacles, a tolerated offset, and (``SimConfig.plan_horizon_s`` > 0; not in round 5's
data) a planning expert that looks ahead as a person picks a line: it foresees pure pursuit on the path and
on the path shifted sideways, and follows the first line that keeps clear of walls and obstacles
(docs/calibration.md, round 5's closed-loop defect). Shared by the recording and closed-loop driving.

Steering sign (docs/design.md section 1): +1 = maximal right. Yaw is counter-clockwise.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from mmx_bench.config import SimConfig
from mmx_bench.sim.truck import HZ, MAX_STEER, WHEELBASE, rig, truck_speed, truck_step
from mmx_bench.sim.world import CELL, World

PATH_DS = 0.05  # spacing of World.path
# A planning expert (SimConfig.plan_horizon_s > 0) tries these lines, the path shifted sideways (m, left +),
# in this order, and takes the first that keeps this clearance (m) from every wall and obstacle
PLAN_SHIFTS = (0.0, 0.15, -0.15, 0.3, -0.3, 0.45, -0.45, 0.6, -0.6)
PLAN_CLEARANCE_M = 0.45


def _path_frame(w: World) -> tuple[np.ndarray, np.ndarray]:
    """The expert's reference path (centre line plus obstacle offsets) and its headings."""
    tangent = np.gradient(w.path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    # a sharp corner has no left vector: keep the centre line there (offsets are 0 at corners)
    ref = w.path + left * w.path_offset[:, None]
    return ref, np.arctan2(tangent[:, 1], tangent[:, 0])


class Route:
    """A world's reference path as the expert follows it; shared by the recording and closed-loop driving.

    The per-step maths is scalar Python (``math``, lists): small numpy calls would cost more than the maths.
    """

    def __init__(self, w: World) -> None:
        self.world = w
        self.ref, self.heading = _path_frame(w)
        self.n = len(self.ref)
        self.ref_xy, self.head, self.widths = self.ref.tolist(), self.heading.tolist(), w.path_width.tolist()
        # path points with an obstacle's offset before each index: any between two indices in O(1)
        self._obstacles_before = np.concatenate([[0], np.cumsum(w.path_offset != 0)]).tolist()

    def obstacle_between(self, lo: int, hi: int) -> bool:
        """Whether an obstacle's offset shifts the path anywhere from index ``lo`` to ``hi`` (inclusive)."""
        lo, hi = max(lo, 0), min(hi, self.n - 1)
        return hi >= lo and self._obstacles_before[hi + 1] > self._obstacles_before[lo]

    @cached_property
    def clearance(self) -> np.ndarray:
        """Distance (m) from each occupancy cell to the nearest wall or obstacle: from the cell's centre to the
        nearest occupied cell's centre, less half a cell (to its edge)."""
        from scipy.ndimage import distance_transform_edt

        return distance_transform_edt(self.world.free) * CELL - CELL / 2

    def clearance_at(self, x: float, y: float) -> float:
        """Distance (m) from a point to the nearest wall or obstacle, at the grid's resolution (0 outside)."""
        ox, oy = self.world.origin
        i, j = math.floor((x - float(ox)) / CELL), math.floor((y - float(oy)) / CELL)
        gy, gx = self.clearance.shape
        return float(self.clearance[j, i]) if 0 <= i < gx and 0 <= j < gy else 0.0

    def nearest(self, idx: int, bx: float, by: float) -> int:
        """The path index nearest the rear axle, searched around the previous ``idx``."""
        lo, hi = max(idx - 20, 0), min(idx + 60, self.n)
        win = self.ref[lo:hi]
        return lo + int(np.argmin((win[:, 0] - bx) ** 2 + (win[:, 1] - by) ** 2))

    def offset(self, idx: int, rx: float, ry: float) -> float:
        """The rig's lateral offset from the reference path at ``idx`` (m, left positive)."""
        (px, py), h = self.ref_xy[idx], self.head[idx]
        return (rx - px) * -math.sin(h) + (ry - py) * math.cos(h)

    def demand(self, idx: int, bx: float, by: float, yaw: float, rx: float, ry: float, u: float, speed_map: float,
               habits: SimConfig) -> float:
        """The expert's steering demand (+1 = right) for a truck (rear axle, yaw, rig; ``u`` its last command)
        on a map driven at ``speed_map``: pure pursuit on the reference path or, for a planning expert, on
        the first line of :data:`PLAN_SHIFTS` that it foresees to keep :data:`PLAN_CLEARANCE_M` (where none
        does, the first of those that keep it longest)."""
        shift = 0.0
        if habits.plan_horizon_s > 0:
            # as a person picks a line: drive each one ahead in the head, take the first that keeps clear
            steps, longest = max(round(habits.plan_horizon_s * HZ), 1), -1
            for line in PLAN_SHIFTS:
                clear = self._steps_clear(idx, bx, by, yaw, u, speed_map, habits, line, steps)
                if clear > longest:
                    shift, longest = line, clear
                if clear == steps:
                    break
        return self.pursuit(idx, bx, by, yaw, rx, ry, truck_speed(speed_map, u), habits, shift)

    def _steps_clear(self, idx: int, bx: float, by: float, yaw: float, u: float, speed_map: float,
                     habits: SimConfig, shift: float, steps: int) -> int:
        """How many of ``steps`` steps of pursuit on the path shifted by ``shift`` keep rig and axle
        :data:`PLAN_CLEARANCE_M` from every wall and obstacle, before the first that does not."""
        for n in range(steps):
            rx, ry = rig(bx, by, yaw)
            speed = truck_speed(speed_map, u)
            u = self.pursuit(idx, bx, by, yaw, rx, ry, speed, habits, shift)
            bx, by, yaw = truck_step(bx, by, yaw, u + habits.steer_trim, speed)
            idx = self.nearest(idx, bx, by)
            if min(self.clearance_at(*rig(bx, by, yaw)), self.clearance_at(bx, by)) < PLAN_CLEARANCE_M:
                return n
        return steps

    def pursuit(self, idx: int, bx: float, by: float, yaw: float, rx: float, ry: float, speed: float,
                habits: SimConfig, shift_m: float = 0.0) -> float:
        """Pure pursuit's steering demand (+1 = right) on the reference path shifted sideways by ``shift_m``."""
        look = min(max(0.7 + 0.45 * speed, 0.9), 1.4) * habits.look_ahead_scale
        j = min(idx + int(look / PATH_DS), self.n - 1)
        tx, ty = self.ref_xy[j]
        shift = shift_m
        if habits.offset_tolerance_m > 0 and not shift_m:  # a shifted line, picked to keep clear, exactly
            # a person lets a small offset be: aim at the path shifted by the offset, up to the tolerance;
            # passing an obstacle (from 0.5 m behind the axle to the aim point) they may aim at the gap itself
            off = self.offset(idx, rx, ry)
            tol = min(habits.offset_tolerance_m, max(0.5 * self.widths[idx] - 0.45, 0.0))
            if self.obstacle_between(idx - int(0.5 / PATH_DS), j):
                tol *= habits.tolerance_near_obstacles
            shift = min(max(off, -tol), tol)
        if shift:
            tx, ty = tx - math.sin(self.head[j]) * shift, ty + math.cos(self.head[j]) * shift
        alpha = math.atan2(ty - by, tx - bx) - yaw
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        delta_left = math.atan2(2.0 * WHEELBASE * math.sin(alpha), look)
        return min(max(-1.15 * delta_left / MAX_STEER, -1.0), 1.0)
