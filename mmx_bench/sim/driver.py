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
        # path points with an obstacle's offset before each index: any between two indices in O(1)
        self._obstacles_before = np.concatenate([[0], np.cumsum(w.path_offset != 0)]).tolist()

    def obstacle_between(self, lo: int, hi: int) -> bool:
        """Whether an obstacle's offset shifts the path anywhere from index ``lo`` to ``hi`` (inclusive)."""
        lo, hi = max(lo, 0), min(hi, self.n - 1)
        return hi >= lo and self._obstacles_before[hi + 1] > self._obstacles_before[lo]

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
            # a person lets a small offset be: aim at the path shifted by the offset, up to the tolerance;
            # passing an obstacle (from 0.5 m behind the axle to the aim point) they may aim at the gap itself
            off = self.offset(idx, rx, ry)
            tol = min(habits.offset_tolerance_m, max(0.5 * self.widths[idx] - 0.45, 0.0))
            if self.obstacle_between(idx - int(0.5 / PATH_DS), j):
                tol *= habits.tolerance_near_obstacles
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


MAX_PACE = 1.4  # m/s, the fastest operator's pace


def draw_pace(rng: np.random.Generator) -> float:
    """The operator's pace on a map (m/s), the first draw of its recording."""
    return float(rng.uniform(0.9, MAX_PACE))


def truck_speed(speed_map: float, u: float) -> float:
    """The operator's pace on a map, slower in turns (``u`` the current command)."""
    return speed_map * (1.0 - 0.35 * abs(u))


@dataclass
class _Hand:
    """The person on the game pad: a lagging command, a released stick with hysteresis, the end stops and
    a little noise turn pure pursuit's demand into the recorded label."""

    habits: SimConfig
    noise: np.random.Generator
    u: float = 0.0
    released: bool = False

    def __post_init__(self) -> None:
        self.lag = 1.0 - math.exp(-DT / self.habits.lag_s)  # first-order response per step

    def label(self, demand: float) -> float:
        self.u += self.lag * (demand - self.u)
        if self.released and abs(demand) > 0.15:
            self.released = False
        elif not self.released and abs(demand) < 0.07 and abs(self.u) < 0.15:
            self.released = True
        if self.released:
            self.u = 0.0
            return 0.0
        if abs(demand) > self.habits.saturate_above and abs(self.u) > 0.8 * self.habits.saturate_above:
            return math.copysign(1.0, demand)  # pushed to the stop
        return min(max(self.u + self.noise.normal(0.0, 0.02), -1.0), 1.0)


@dataclass
class _Swerves:
    """Recovery data: now and then the truck executes the label plus a swerve while the label stays the
    expert's correction. Drawn every step whether or not swerves are on, from the swerves' own stream."""

    every_s: float
    rng: np.random.Generator
    size: float = 0.0
    left_s: float = 0.0

    def extra(self, offset_m: float, width_m: float) -> float:
        """The swerve added to this step's executed command."""
        draw = self.rng.uniform()
        if self.left_s <= 0 and self.every_s > 0 and draw < DT / self.every_s:
            self.size = self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.4, 0.9)
            self.left_s = self.rng.uniform(0.6, 1.4)
        if abs(offset_m) > 0.3 * width_m:
            self.left_s = 0.0  # never swerve into the wall
        out = self.size if self.left_s > 0 else 0.0
        self.left_s -= DT
        return out


def _episode_start(w: World, route: Route, starts: np.random.Generator) -> tuple[int, float, float, float,
                                                                               float, float] | None:
    """A new episode somewhere on the route, off-centre and mis-aligned: (path index, rear axle x, y, yaw,
    rig x, y), or None where the start pose is not free."""
    k = int(starts.integers(0, max(route.n - int(8.0 / PATH_DS), 1)))
    lat = starts.uniform(-0.3, 0.3) * (route.widths[k] - 0.6)
    yaw = float(route.head[k] + starts.normal(0.0, np.radians(12.0)))
    (px, py), h = route.ref_xy[k], route.head[k]
    rx, ry = px - math.sin(h) * lat, py + math.cos(h) * lat  # the rig
    if not w.free_at(rx, ry, 0.2):
        return None
    return k, rx - RIG_AHEAD * math.cos(yaw), ry - RIG_AHEAD * math.sin(yaw), yaw, rx, ry


def drive(w: World, n_frames: int, rng: np.random.Generator, habits: SimConfig | None = None) -> Drive:
    """Record ``n_frames`` frames: episodes along the route, restarted when they end.

    ``habits`` sets the look-ahead, the swerves, the tolerated offset, the reaction lag, when the
    stick goes to its stop and the steering trim (corridor widths and legs are the world's).

    The recording of ``n`` frames is a prefix of the recording of more frames (same ``rng``).
    The episode starts, the hand's noise and the swerves draw from three separate streams, so two
    recordings that differ in one habit (say the swerve rate) start their episodes at the same poses.
    """
    route = Route(w)
    habits = habits or SimConfig()
    speed_map = draw_pace(rng)  # first: closed-loop driving draws the same pace from a fresh stream
    starts, hand_noise, swerve_rng = rng.spawn(3)
    poses, labels, times, demands = [], [], [], []
    t_clock = 0.0
    while len(labels) < n_frames:
        start = _episode_start(w, route, starts)
        if start is None:
            continue
        idx, bx, by, yaw, rx, ry = start
        hand, swerves = _Hand(habits, hand_noise), _Swerves(habits.swerve_every_s, swerve_rng)
        while len(labels) < n_frames:
            idx = route.nearest(idx, bx, by)
            if idx >= route.n - int(1.5 / PATH_DS):
                break  # the end of the route
            speed = truck_speed(speed_map, hand.u)
            demand = route.pursuit(idx, bx, by, yaw, rx, ry, speed, habits)
            label = hand.label(demand)
            poses.append((rx, ry, yaw))
            labels.append(label)
            times.append(t_clock)
            demands.append(demand)
            t_clock += DT
            # the truck's steering trim pulls it to one side; the person corrects only what the drift causes
            executed = label + habits.steer_trim + swerves.extra(route.offset(idx, rx, ry), route.widths[idx])
            bx, by, yaw = truck_step(bx, by, yaw, executed, speed)
            rx, ry = rig(bx, by, yaw)
            if not w.free_at(rx, ry, 0.12):
                break  # touched something: a new episode
        t_clock += 10.0  # a gap in the clock between episodes
    return Drive(np.array(poses[:n_frames]).reshape(-1, 3), np.array(labels[:n_frames], dtype=np.float32),
                 np.array(times[:n_frames], dtype=np.float64), np.array(demands[:n_frames], dtype=np.float32))
