"""The 1/6-scale truck and its human-like expert driver, at the paper's 5 Hz.

The truck is a kinematic bicycle (wheelbase 0.55 m, steering limited to +-30 deg).
The expert is pure pursuit on the route's centre line, shifted sideways to pass
obstacles, with what makes a person's game-pad recording look like the paper's
(section IV-B histogram: many exact zeros, saturation in sharp turns):

- a released stick: below a small demand the command is exactly 0, with hysteresis;
- a push to the end stop in sharp turns (the demand saturates at +-1);
- reaction lag (a first-order response, tau 0.3 s) and a little hand noise.

Recovery: every episode starts off-centre and mis-aligned, and now and then the
truck is perturbed (it executes the expert's command plus a swerve) while the label
stays the expert's corrective command, so the data teach how to return to the centre.

Steering sign (docs/design.md section 1): +1 = maximal right. Yaw is counter-clockwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmx_bench.config import SimConfig
from mmx_bench.sim.world import World

HZ = 5.0
DT = 1.0 / HZ
WHEELBASE = 0.55  # m (a 1/6-scale pickup)
MAX_STEER = np.radians(30.0)
RIG_AHEAD = 0.35  # sensors sit this far ahead of the rear axle
PATH_DS = 0.05  # spacing of World.path


@dataclass
class Drive:
    """One map's recording: rig poses (x, y, yaw), steering labels, times, and what the expert aimed at."""

    pose: np.ndarray  # [N, 3] float64
    steer: np.ndarray  # [N] float32
    time: np.ndarray  # [N] float64
    demand: np.ndarray  # [N] float32: pure pursuit's command from the true pose, before the hand's habits


def habit_floor(steer: np.ndarray, demand: np.ndarray, n_bins: int = 200) -> float:
    """The part of the labels' MSE that the expert's habits add and no frame can show: the labels' mean
    squared deviation from their mean given the demand (``n_bins`` quantile bins of it).

    The demand is a function of the true pose and the route, which the sensors see; the lag, the
    released stick's hysteresis, the stop and the hand's noise depend on the past. So no network can
    beat this floor by much (it may see a little of the past in the pose), and a floor large beside the
    networks' errors pulls every ratio of their MSEs towards 1.
    """
    if len(steer) == 0:
        return 0.0
    d = np.clip(demand.astype(np.float64), -1.0, 1.0)
    edges = np.quantile(d, np.linspace(0.0, 1.0, n_bins + 1))
    b = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, n_bins - 1)
    mean = np.bincount(b, steer, n_bins) / np.maximum(np.bincount(b, None, n_bins), 1)
    return float(np.mean((steer - mean[b]) ** 2))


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
        self.ref, self.heading = _path_frame(w)
        self.n = len(self.ref)
        self.ref_xy, self.head, self.widths = self.ref.tolist(), self.heading.tolist(), w.path_width.tolist()

    def nearest(self, idx: int, bx: float, by: float) -> int:
        """The path index nearest the rear axle, searched around the previous ``idx``."""
        lo, hi = max(idx - 20, 0), min(idx + 60, self.n)
        win = self.ref[lo:hi]
        return lo + int(np.argmin((win[:, 0] - bx) ** 2 + (win[:, 1] - by) ** 2))

    def offset(self, idx: int, rx: float, ry: float) -> float:
        """The rig's lateral offset from the reference path at ``idx`` (m, left positive)."""
        (px, py), h = self.ref_xy[idx], self.head[idx]
        return (rx - px) * -math.sin(h) + (ry - py) * math.cos(h)

    def pursuit(self, idx: int, bx: float, by: float, yaw: float, rx: float, ry: float, speed: float,
                habits: SimConfig) -> float:
        """The expert's steering demand (+1 = right): pure pursuit on the reference path."""
        look = min(max(0.7 + 0.45 * speed, 0.9), 1.4) * habits.look_ahead_scale
        j = min(idx + int(look / PATH_DS), self.n - 1)
        tx, ty = self.ref_xy[j]
        if habits.offset_tolerance_m > 0:
            # a person lets a small offset be: aim at the path shifted by the offset, up to the tolerance
            off = self.offset(idx, rx, ry)
            tol = min(habits.offset_tolerance_m, max(0.5 * self.widths[idx] - 0.45, 0.0))
            shift = min(max(off, -tol), tol)
            tx, ty = tx - math.sin(self.head[j]) * shift, ty + math.cos(self.head[j]) * shift
        alpha = math.atan2(ty - by, tx - bx) - yaw
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        delta_left = math.atan2(2.0 * WHEELBASE * math.sin(alpha), look)
        return min(max(-1.15 * delta_left / MAX_STEER, -1.0), 1.0)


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


def draw_pace(rng: np.random.Generator) -> float:
    """The operator's pace on a map (m/s), the first draw of its recording."""
    return float(rng.uniform(0.9, 1.4))


def truck_speed(speed_map: float, u: float) -> float:
    """The operator's pace on a map, slower in turns (``u`` the current command)."""
    return speed_map * (1.0 - 0.35 * abs(u))


def drive(w: World, n_frames: int, rng: np.random.Generator, habits: SimConfig | None = None) -> Drive:
    """Record ``n_frames`` frames: episodes along the route, restarted when they end.

    ``habits`` sets the look-ahead, the swerves, the tolerated offset, the reaction lag, when the
    stick goes to its stop and the steering trim (corridor widths and legs are the world's).

    The recording of ``n`` frames is a prefix of the recording of more frames (same ``rng``).
    The episode starts, the hand's noise and the swerves draw from three separate streams, so two
    recordings that differ in one habit (say the swerve rate) start their episodes at the same poses.
    """
    route = Route(w)
    n_path, ref_xy, head, widths = route.n, route.ref_xy, route.head, route.widths
    habits = habits or SimConfig()
    lag = 1.0 - math.exp(-DT / habits.lag_s)  # first-order response per step
    speed_map = draw_pace(rng)  # first: closed-loop driving draws the same pace from a fresh stream
    starts, hand, swerves = rng.spawn(3)
    poses, labels, times, demands = [], [], [], []
    t_clock = 0.0
    while len(labels) < n_frames:
        # a new episode: somewhere on the route, off-centre and mis-aligned
        k = int(starts.integers(0, max(n_path - int(8.0 / PATH_DS), 1)))
        width = widths[k]
        lat = starts.uniform(-0.3, 0.3) * (width - 0.6)
        yaw = float(head[k] + starts.normal(0.0, np.radians(12.0)))
        rx, ry = ref_xy[k][0] - math.sin(head[k]) * lat, ref_xy[k][1] + math.cos(head[k]) * lat  # the rig
        bx, by = rx - RIG_AHEAD * math.cos(yaw), ry - RIG_AHEAD * math.sin(yaw)  # the rear axle
        if not w.free_at(rx, ry, 0.2):
            continue
        u, released, perturb, perturb_left = 0.0, False, 0.0, 0.0
        idx = k
        while len(labels) < n_frames:
            # --- the expert: pure pursuit on the reference path -----------------------
            idx = route.nearest(idx, bx, by)
            if idx >= n_path - int(1.5 / PATH_DS):
                break  # the end of the route
            speed = truck_speed(speed_map, u)
            demand = route.pursuit(idx, bx, by, yaw, rx, ry, speed, habits)
            # --- the human: lag, noise, released stick, end stops -----------------------
            u += lag * (demand - u)
            if released and abs(demand) > 0.15:
                released = False
            elif not released and abs(demand) < 0.07 and abs(u) < 0.15:
                released = True
            if released:
                label = 0.0
                u = 0.0
            elif abs(demand) > habits.saturate_above and abs(u) > 0.8 * habits.saturate_above:
                label = math.copysign(1.0, demand)  # pushed to the stop
            else:
                label = min(max(u + hand.normal(0.0, 0.02), -1.0), 1.0)
            poses.append((rx, ry, yaw))
            labels.append(label)
            times.append(t_clock)
            demands.append(demand)
            t_clock += DT
            # --- perturbations (recovery data): the truck swerves, the label corrects ----
            # drawn whether or not swerves are on, from the swerves' own stream
            swerve = swerves.uniform()
            if perturb_left <= 0 and habits.swerve_every_s > 0 and swerve < DT / habits.swerve_every_s:
                perturb = swerves.choice([-1.0, 1.0]) * swerves.uniform(0.4, 0.9)
                perturb_left = swerves.uniform(0.6, 1.4)
            if abs(route.offset(idx, rx, ry)) > 0.3 * widths[idx]:
                perturb_left = 0.0  # never swerve into the wall
            # the truck's steering trim pulls it to one side; the person corrects only what the drift causes
            executed = label + habits.steer_trim + (perturb if perturb_left > 0 else 0.0)
            perturb_left -= DT
            bx, by, yaw = truck_step(bx, by, yaw, executed, speed)
            rx, ry = rig(bx, by, yaw)
            if not w.free_at(rx, ry, 0.12):
                break  # touched something: a new episode
        t_clock += 10.0  # a gap in the clock between episodes
    return Drive(np.array(poses[:n_frames]).reshape(-1, 3), np.array(labels[:n_frames], dtype=np.float32),
                 np.array(times[:n_frames], dtype=np.float64), np.array(demands[:n_frames], dtype=np.float32))
