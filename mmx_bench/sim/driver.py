"""The human-like expert driver's recording of a map, at the paper's 5 Hz.

The expert steers the truck (``sim/truck.py``) by its demand on the route (``sim/route.py``: pure pursuit on
the centre line, shifted sideways to pass obstacles), with what makes a person's game-pad recording look
like the paper's (section IV-B histogram: many exact zeros, saturation in sharp turns):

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
from mmx_bench.sim.route import PATH_DS, Route
from mmx_bench.sim.truck import DT, RIG_AHEAD, draw_pace, rig, truck_speed, truck_step
from mmx_bench.sim.world import World


@dataclass
class Drive:
    """One map's recording: rig poses (x, y, yaw), steering labels, times, and what the expert aimed at."""

    pose: np.ndarray  # [N, 3] float64
    steer: np.ndarray  # [N] float32
    time: np.ndarray  # [N] float64
    demand: np.ndarray  # [N] float32: the expert's demand from the true pose, before the hand's habits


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
            demand = route.demand(idx, bx, by, yaw, rx, ry, hand.u, speed_map, habits)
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
