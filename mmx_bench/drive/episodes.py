"""Closed-loop episodes: a policy steers the truck, the sensors are rendered where the truck really is.

All episodes of one policy step together: at each 5 Hz step every running episode's frame is
rendered at its truck's pose, its schedule's failure masks are applied (docs/design.md section 2),
and one batched forward gives every episode's command. The truck is the recording's kinematic
bicycle with the same steering trim and pace (``mmx_bench.sim.truck``).

Interventions (Bojarski et al. 2016, PilotNet): after a step that brings the sensor rig or the rear
axle closer than ``clearance_m`` to a wall or obstacle (a distance field of the map's occupancy grid,
0.1 m cells), heads the truck more than ``heading_limit_deg`` off the path's direction, or when the
policy answered with a non-finite command, the expert takes over: the truck is put back on the
reference path at the rig's nearest point, heading along it, and the expert (its demand, ``Route.demand``,
without the human habits) drives ``round(takeover_s x 5)`` steps before the policy has the wheel again. Contact with a
wall (the recording's 0.12 m at the rig) is also counted as a collision. The step log records where
each command took the truck (before any reset), so an intervention is drawn where it happened.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from mmx_bench.config import DriveConfig, SimConfig
from mmx_bench.drive.schedules import SCHEDULES, Schedule, make_schedule
from mmx_bench.sensors import apply_failure
from mmx_bench.sim.render import Renderer
from mmx_bench.sim.route import PATH_DS, Route
from mmx_bench.sim.truck import HZ, MAX_PACE, RIG_AHEAD, rig, truck_speed, truck_step
from mmx_bench.sim.world import World

CONTACT_M = 0.12  # the recording's "touched something"
HEADING_DS = 1.0  # the path's direction is taken over this far ahead (smooths the corners)
# A heading counts as "on the path" when it is close to the path's direction anywhere from 1 m behind to
# 2 m ahead: turning into a corner is not leaving the path.
HEADING_WINDOW = tuple(range(-int(1.0 / PATH_DS), int(2.0 / PATH_DS) + 1, int(0.25 / PATH_DS)))
# Start poses: a little off-centre and mis-aligned, with this much more than the clearance around them
START_LAT_M, START_YAW_SD_DEG, START_MARGIN_M, START_DRAWS = 0.1, 4.0, 0.1, 100
END_OF_ROUTE_M = 1.5  # an episode ends this close to its route's end

# A policy maps the masked raw batch (cams uint8 [E, 3, 3, H, W], lidar float32 [E, 2, 16, 450]; None unrendered)
# and the expert's command at each truck's true state (numpy [E]) to {"steer": [E]} and optionally {"route": [E]}.
Policy = Callable[[Tensor | None, Tensor | None, np.ndarray], dict[str, np.ndarray]]


@dataclass
class DriveMap:
    """A test map ready to drive: the world, the expert's route on it (with the distance from every point to
    the nearest wall or obstacle) and the operator's pace (m/s)."""

    world: World
    speed_map: float
    route: Route = field(init=False)

    def __post_init__(self) -> None:
        self.route = Route(self.world)

    def clearance_at(self, x: float, y: float) -> float:
        """Distance (m) from a point to the nearest wall or obstacle, at the grid's resolution (0 outside)."""
        return self.route.clearance_at(x, y)


@dataclass(frozen=True)
class Episode:
    map_index: int
    start: int  # index on the route
    lat: float  # start offset from the reference path (m, left positive)
    dyaw: float  # start heading error (rad)
    schedule: Schedule


def plan_episodes(maps: list[DriveMap], cfg: DriveConfig) -> list[Episode]:
    """Every (map, start, schedule) episode, seeded by ``cfg.seed`` only: the same for every network."""
    n_steps = round(cfg.duration_s * HZ)
    out = []
    for m, dm in enumerate(maps):
        r = dm.route
        need = int((cfg.duration_s * MAX_PACE + 2.0) / PATH_DS)  # the path an episode may drive at full pace
        for s in range(cfg.starts_per_map):
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, m, s]))
            for _ in range(START_DRAWS):  # a start in free space, a little off-centre and mis-aligned
                k = int(rng.integers(0, max(r.n - need, 1)))
                lat = float(rng.uniform(-START_LAT_M, START_LAT_M))
                dyaw = float(rng.normal(0.0, math.radians(START_YAW_SD_DEG)))
                bx, by, yaw = _on_path(r, k, lat, dyaw)
                if min(dm.clearance_at(*rig(bx, by, yaw)), dm.clearance_at(bx, by)) >= cfg.clearance_m + START_MARGIN_M:
                    break
            else:
                raise ValueError(f"test map {m}: no start with {cfg.clearance_m + START_MARGIN_M:.2f} m of clearance "
                                 f"in {START_DRAWS} draws (drive.clearance_m too large for these corridors?)")
            for code, name in enumerate(SCHEDULES):
                srng = np.random.default_rng(np.random.SeedSequence([cfg.seed, m, s, 1000 + code]))
                sched = make_schedule(name, n_steps, HZ, srng, (cfg.mixed_lo_s, cfg.mixed_hi_s))
                out.append(Episode(m, k, lat, dyaw, sched))
    return out


@dataclass
class EpisodeLog:
    """One episode, step by step (``T`` = steps driven)."""

    episode: Episode
    pose: np.ndarray  # [T, 3] rig x, y, yaw where the sensors were rendered
    after: np.ndarray  # [T, 2] rig x, y where the step's command took the truck (before a reset)
    command: np.ndarray  # [T] the policy's answer (NaN allowed)
    executed: np.ndarray  # [T] what steered the truck (the policy's, clipped, or the expert's)
    expert: np.ndarray  # [T] the expert's command at the same state
    route: np.ndarray  # [T] MMEN's chosen sensor (0..3), -1 for a network without a route
    case: np.ndarray  # [T]
    autonomous: np.ndarray  # [T] bool: the policy had the wheel
    intervention: np.ndarray  # [T] bool: the expert took over after this step
    collision: np.ndarray  # [T] bool
    offset: np.ndarray  # [T] lateral offset from the reference path where the command took the rig (m)
    speed: np.ndarray  # [T] m/s


@dataclass
class _Truck:
    bx: float
    by: float
    yaw: float
    idx: int
    u: float = 0.0  # the last executed command (the pace slows in turns)
    takeover_left: int = 0  # steps the expert still drives
    done: bool = False
    rows: list = field(default_factory=list)


def _on_path(r: Route, idx: int, lat: float = 0.0, dyaw: float = 0.0) -> tuple[float, float, float]:
    """The rear axle (x, y) and yaw of a truck whose rig is ``lat`` off the path at ``idx``."""
    yaw = _path_yaw(r, idx) + dyaw
    rx, ry = r.ref_xy[idx][0] - math.sin(r.head[idx]) * lat, r.ref_xy[idx][1] + math.cos(r.head[idx]) * lat
    return rx - RIG_AHEAD * math.cos(yaw), ry - RIG_AHEAD * math.sin(yaw), yaw


def _path_yaw(r: Route, idx: int) -> float:
    j = min(idx + int(HEADING_DS / PATH_DS), r.n - 1)
    (x0, y0), (x1, y1) = r.ref_xy[idx], r.ref_xy[j]
    return math.atan2(y1 - y0, x1 - x0) if j > idx else r.head[idx]


def heading_error(r: Route, idx: int, yaw: float) -> float:
    """How far (rad) ``yaw`` is from the path's direction near ``idx`` (the closest over the window)."""
    best = math.pi
    for d in HEADING_WINDOW:
        j = min(max(idx + d, 0), r.n - 1)
        best = min(best, abs((yaw - _path_yaw(r, j) + math.pi) % (2 * math.pi) - math.pi))
    return best


class _Row(NamedTuple):
    """One step of one episode, as :class:`EpisodeLog` keeps it."""

    command: float  # the policy's answer (NaN allowed)
    executed: float  # what steered the truck
    expert: float  # the expert's command at the same state
    autonomous: bool
    intervention: bool
    collision: bool
    offset: float
    speed: float
    after_x: float  # where the command took the rig (before any reset)
    after_y: float
    x: float  # the rig pose the sensors were rendered at
    y: float
    yaw: float
    route: int
    case: int


@dataclass
class _Drive:
    """What stays fixed while a policy drives: the maps, their renderers (none where nothing is rendered), one
    noise stream per episode."""

    maps: list[DriveMap]
    episodes: list[Episode]
    cfg: DriveConfig
    habits: SimConfig
    renderers: list[Renderer]
    streams: list[np.random.Generator]

    @classmethod
    def of(cls, maps: list[DriveMap], episodes: list[Episode], cfg: DriveConfig, habits: SimConfig,
           render_seed: int, render: bool = True) -> _Drive:
        renderers = [Renderer(dm.world, np.random.default_rng(np.random.SeedSequence([render_seed, m])),
                              noise_std=habits.camera_noise, blur_px=habits.camera_blur_px)
                     for m, dm in enumerate(maps)] if render else []
        # one stream per episode, keyed by what the episode is (map, start, schedule), not by its place in the list
        streams = [np.random.default_rng(np.random.SeedSequence(
            [render_seed, ep.map_index, ep.start, SCHEDULES.index(ep.schedule.name)])) for ep in episodes]
        return cls(maps, episodes, cfg, habits, renderers, streams)

    def observe(self, trucks: list[_Truck], live: list[int],
                t: int) -> tuple[list, np.ndarray, Tensor | None, Tensor | None]:
        """Each live truck's rig pose and expert command, and the masked sensor batch rendered there (if any)."""
        poses, expert = [], []
        for e in live:
            tr, dm = trucks[e], self.maps[self.episodes[e].map_index]
            rx, ry = rig(tr.bx, tr.by, tr.yaw)
            poses.append((rx, ry, tr.yaw))
            expert.append(dm.route.demand(tr.idx, tr.bx, tr.by, tr.yaw, rx, ry, tr.u, dm.speed_map, self.habits))
        if not self.renderers:
            return poses, np.array(expert), None, None
        rendered = [self.renderers[self.episodes[e].map_index].frame(np.array(pose), self.streams[e])
                    for e, pose in zip(live, poses, strict=True)]
        cams = torch.from_numpy(np.stack([c for c, _ in rendered]))
        # quantised as the dataset stores the scan (float16)
        lidar = torch.from_numpy(np.stack([lv for _, lv in rendered]).astype(np.float16).astype(np.float32))
        case = torch.tensor([int(self.episodes[e].schedule.case[t]) for e in live])
        cam_off = torch.tensor([int(self.episodes[e].schedule.cam_off[t]) for e in live])
        cams, lidar = apply_failure(cams, lidar, case, cam_off)
        return poses, np.array(expert), cams, lidar


def run_episodes(policy: Policy, maps: list[DriveMap], episodes: list[Episode], cfg: DriveConfig,
                 habits: SimConfig, render_seed: int = 0, on_step: Callable[[int, int], None] | None = None,
                 keep_frames: int | None = None, render: bool = True) -> tuple[list[EpisodeLog], list[tuple]]:
    """Drive every episode with ``policy``; returns their logs and, if ``keep_frames`` names an episode,
    that episode's masked inputs at each step (for the animation).

    ``render=False`` renders no frame and hands the policy None for both inputs: for a policy that needs
    none (the expert), the same logs in a small part of the time.

    ``render_seed`` fixes the cameras' noise, one stream per episode: the same policy, seed and episode
    give the same log, whichever other episodes drive beside it.
    """
    if keep_frames is not None and not render:
        raise ValueError("run_episodes: keep_frames needs render=True (the frames are what is rendered)")
    n_steps = round(cfg.duration_s * HZ)
    drive = _Drive.of(maps, episodes, cfg, habits, render_seed, render)
    trucks = [_Truck(*_on_path(maps[ep.map_index].route, ep.start, ep.lat, ep.dyaw), idx=ep.start) for ep in episodes]
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    for t in range(n_steps):
        live = [e for e, tr in enumerate(trucks) if not tr.done]
        if not live:
            break
        poses, expert, cams, lidar = drive.observe(trucks, live, t)
        out = policy(cams, lidar, expert)
        command = np.asarray(out["steer"], dtype=np.float64).reshape(-1)
        route = np.asarray(out.get("route", np.full(len(live), -1)), dtype=np.int64).reshape(-1)
        if keep_frames is not None and keep_frames in live:
            i = live.index(keep_frames)
            frames.append((cams[i].numpy(), lidar[i].numpy()))
        for i, e in enumerate(live):
            tr, ep = trucks[e], episodes[e]
            dm = maps[ep.map_index]
            tr.rows.append(_step(tr, dm, cfg, habits, command[i], expert[i], poses[i], route[i],
                                 int(ep.schedule.case[t])))
            tr.done = tr.idx >= dm.route.n - int(END_OF_ROUTE_M / PATH_DS)
        if on_step is not None:
            on_step(t + 1, n_steps)
    return [_log(ep, tr.rows) for ep, tr in zip(episodes, trucks, strict=True)], frames


def _step(tr: _Truck, dm: DriveMap, cfg: DriveConfig, habits: SimConfig, command: float, expert: float,
          pose: tuple[float, float, float], route: int, case: int) -> _Row:
    """Move one truck by one step under the policy's ``command`` (or the expert's), judge where it got
    to, hand over if it must; the step's log row."""
    r, w = dm.route, dm.world
    auto = tr.takeover_left == 0
    bad_command = auto and not math.isfinite(command)
    executed = min(max(command, -1.0), 1.0) if auto and not bad_command else expert
    speed = truck_speed(dm.speed_map, tr.u)
    tr.bx, tr.by, tr.yaw = truck_step(tr.bx, tr.by, tr.yaw, executed + habits.steer_trim, speed)
    tr.u = executed
    tr.idx = r.nearest(tr.idx, tr.bx, tr.by)
    rx, ry = rig(tr.bx, tr.by, tr.yaw)
    rig_idx = r.nearest(tr.idx, rx, ry)
    offset = r.offset(rig_idx, rx, ry)
    collision = not w.free_at(rx, ry, CONTACT_M)
    near = min(dm.clearance_at(rx, ry), dm.clearance_at(tr.bx, tr.by)) < cfg.clearance_m
    unsafe = collision or near or heading_error(r, tr.idx, tr.yaw) > math.radians(cfg.heading_limit_deg)
    intervene = auto and (unsafe or bad_command)
    if not auto:
        tr.takeover_left -= 1
    if intervene or collision:  # the expert puts the truck back on its path and drives on
        tr.bx, tr.by, tr.yaw = _on_path(r, rig_idx)
        tr.idx = r.nearest(tr.idx, tr.bx, tr.by)
    if intervene:
        tr.takeover_left = max(round(cfg.takeover_s * HZ), 1)
    return _Row(command, executed, expert, auto, intervene, collision, offset, speed, rx, ry, *pose, route, case)


def _log(ep: Episode, rows: list[_Row]) -> EpisodeLog:
    a = np.array(rows, dtype=np.float64).reshape(-1, len(_Row._fields))
    col = {name: a[:, i] for i, name in enumerate(_Row._fields)}
    return EpisodeLog(ep, pose=np.stack([col["x"], col["y"], col["yaw"]], 1),
                      after=np.stack([col["after_x"], col["after_y"]], 1), command=col["command"],
                      executed=col["executed"], expert=col["expert"], route=col["route"].astype(np.int64),
                      case=col["case"].astype(np.int64), autonomous=col["autonomous"] > 0,
                      intervention=col["intervention"] > 0, collision=col["collision"] > 0, offset=col["offset"],
                      speed=col["speed"])
