"""Closed-loop episodes: a policy steers the truck, the sensors are rendered where the truck really is.

All episodes of one policy step together: at each 5 Hz step every running episode's frame is
rendered at its truck's pose, its schedule's failure masks are applied (docs/design.md section 2),
and one batched forward gives every episode's command. The truck is the recording's kinematic
bicycle with the same steering trim and pace (``mmx_bench.sim.driver``).

Interventions (Bojarski et al. 2016, PilotNet): when the truck comes closer to a wall or obstacle
than ``clearance_m``, heads more than ``heading_limit_deg`` off the path's direction, or the policy
answers with a non-finite command, the expert takes over: the truck is put back on the reference
path at its nearest point, heading along it, and the expert (pure pursuit, no human habits) drives
``takeover_s`` before the policy has the wheel again. Contact with a wall (the recording's 0.12 m)
is also counted as a collision.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from mmx_bench.config import DriveConfig, SimConfig
from mmx_bench.drive.schedules import SCHEDULES, Schedule, make_schedule
from mmx_bench.sensors import apply_failure
from mmx_bench.sim.driver import DT, HZ, PATH_DS, RIG_AHEAD, Route, rig, truck_speed, truck_step
from mmx_bench.sim.render import Renderer
from mmx_bench.sim.world import World

CONTACT_M = 0.12  # the recording's "touched something"
HEADING_DS = 1.0  # the path's direction is taken over this far ahead (smooths the corners)
# A heading counts as "on the path" when it is close to the path's direction anywhere from 1 m behind to
# 2 m ahead: turning into a corner is not leaving the path.
HEADING_WINDOW = tuple(range(-int(1.0 / PATH_DS), int(2.0 / PATH_DS) + 1, int(0.25 / PATH_DS)))

# A policy maps the masked raw batch (cams uint8 [E, 3, 3, H, W], lidar float32 [E, 2, 16, 450]) and the
# expert's command at each truck's true state (numpy [E]) to {"steer": [E]} and optionally {"route": [E]}.
Policy = Callable[[torch.Tensor, torch.Tensor, np.ndarray], dict[str, np.ndarray]]


@dataclass
class DriveMap:
    """A test map ready to drive: the world, the expert's route on it and the operator's pace (m/s)."""

    world: World
    speed_map: float
    route: Route = field(init=False)

    def __post_init__(self) -> None:
        self.route = Route(self.world)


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
        need = int((cfg.duration_s * 1.4 + 2.0) / PATH_DS)  # the path an episode may drive at full pace
        for s in range(cfg.starts_per_map):
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, m, s]))
            for _ in range(100):  # a start in free space, a little off-centre and mis-aligned
                k = int(rng.integers(0, max(r.n - need, 1)))
                lat = float(rng.uniform(-0.1, 0.1))
                dyaw = float(rng.normal(0.0, math.radians(4.0)))
                rx, ry = r.ref_xy[k][0] - math.sin(r.head[k]) * lat, r.ref_xy[k][1] + math.cos(r.head[k]) * lat
                if dm.world.free_at(rx, ry, cfg.clearance_m + 0.1):
                    break
            for code, name in enumerate(SCHEDULES):
                srng = np.random.default_rng(np.random.SeedSequence([cfg.seed, m, s, 1000 + code]))
                sched = make_schedule(name, n_steps, HZ, srng, (cfg.mixed_lo_s, cfg.mixed_hi_s))
                out.append(Episode(m, k, lat, dyaw, sched))
    return out


@dataclass
class EpisodeLog:
    """One episode, step by step (``T`` = steps driven); poses are where the sensors were rendered."""

    episode: Episode
    pose: np.ndarray  # [T, 3] rig x, y, yaw
    command: np.ndarray  # [T] the policy's answer (NaN allowed)
    executed: np.ndarray  # [T] what steered the truck (the policy's, clipped, or the expert's)
    expert: np.ndarray  # [T] the expert's command at the same state
    route: np.ndarray  # [T] MMEN's chosen sensor (0..3), -1 for a network without a route
    case: np.ndarray  # [T]
    autonomous: np.ndarray  # [T] bool: the policy had the wheel
    intervention: np.ndarray  # [T] bool: the expert took over after this step
    collision: np.ndarray  # [T] bool
    offset: np.ndarray  # [T] lateral offset from the reference path (m)
    speed: np.ndarray  # [T] m/s


@dataclass
class _Truck:
    bx: float
    by: float
    yaw: float
    idx: int
    u: float = 0.0  # the last executed command (the pace slows in turns)
    takeover_left: float = 0.0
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


def run_episodes(policy: Policy, maps: list[DriveMap], episodes: list[Episode], cfg: DriveConfig,
                 habits: SimConfig, render_seed: int = 0, on_step: Callable[[int, int], None] | None = None,
                 keep_frames: int | None = None) -> tuple[list[EpisodeLog], list[tuple[np.ndarray, np.ndarray]]]:
    """Drive every episode with ``policy``; returns their logs and, if ``keep_frames`` names an episode,
    that episode's masked inputs at each step (for the animation).

    ``render_seed`` fixes the cameras' noise: the same policy, seed and episodes give the same logs.
    """
    n_steps = round(cfg.duration_s * HZ)
    renderers = [Renderer(dm.world, np.random.default_rng(np.random.SeedSequence([render_seed, m])))
                 for m, dm in enumerate(maps)]
    trucks = []
    for ep in episodes:
        r = maps[ep.map_index].route
        trucks.append(_Truck(*_on_path(r, ep.start, ep.lat, ep.dyaw), idx=ep.start))
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    limit = math.radians(cfg.heading_limit_deg)
    for t in range(n_steps):
        live = [e for e, tr in enumerate(trucks) if not tr.done]
        if not live:
            break
        poses, expert = [], []
        for e in live:
            tr, dm = trucks[e], maps[episodes[e].map_index]
            rx, ry = rig(tr.bx, tr.by, tr.yaw)
            poses.append((rx, ry, tr.yaw))
            speed = truck_speed(dm.speed_map, tr.u)
            expert.append(dm.route.pursuit(tr.idx, tr.bx, tr.by, tr.yaw, rx, ry, speed, habits))
        rendered = [renderers[episodes[e].map_index].frame(np.array(p)) for e, p in zip(live, poses, strict=True)]
        cams = torch.from_numpy(np.stack([c for c, _ in rendered]))
        lidar = torch.from_numpy(np.stack([lv for _, lv in rendered]).astype(np.float16).astype(np.float32))
        case = torch.tensor([int(episodes[e].schedule.case[t]) for e in live])
        cam_off = torch.tensor([int(episodes[e].schedule.cam_off[t]) for e in live])
        cams, lidar = apply_failure(cams, lidar, case, cam_off)
        expert_np = np.array(expert)
        out = policy(cams, lidar, expert_np)
        command = np.asarray(out["steer"], dtype=np.float64).reshape(-1)
        route = np.asarray(out.get("route", np.full(len(live), -1)), dtype=np.int64).reshape(-1)
        if keep_frames is not None and keep_frames in live:
            i = live.index(keep_frames)
            frames.append((cams[i].numpy(), lidar[i].numpy()))
        for i, e in enumerate(live):
            tr, dm, ep = trucks[e], maps[episodes[e].map_index], episodes[e]
            r, w = dm.route, dm.world
            auto = tr.takeover_left <= 0
            bad_command = auto and not math.isfinite(command[i])
            executed = min(max(command[i], -1.0), 1.0) if auto and not bad_command else expert_np[i]
            speed = truck_speed(dm.speed_map, tr.u)
            rx0, ry0 = poses[i][0], poses[i][1]
            offset = r.offset(tr.idx, rx0, ry0)
            tr.bx, tr.by, tr.yaw = truck_step(tr.bx, tr.by, tr.yaw, executed + habits.steer_trim, speed)
            tr.u = executed
            tr.idx = r.nearest(tr.idx, tr.bx, tr.by)
            rx, ry = rig(tr.bx, tr.by, tr.yaw)
            heading_err = heading_error(r, tr.idx, tr.yaw)
            collision = not w.free_at(rx, ry, CONTACT_M)
            unsafe = collision or not w.free_at(rx, ry, cfg.clearance_m) or heading_err > limit
            intervene = auto and (unsafe or bad_command)
            if not auto:
                tr.takeover_left -= DT
            if intervene or collision:  # the expert puts the truck back on its path and drives on
                tr.bx, tr.by, tr.yaw = _on_path(r, tr.idx)
            if intervene:
                tr.takeover_left = cfg.takeover_s
            tr.rows.append((*poses[i], command[i], executed, expert_np[i], route[i], int(ep.schedule.case[t]),
                            auto, intervene, collision, offset, speed))
            if tr.idx >= r.n - int(1.5 / PATH_DS):
                tr.done = True  # the end of the route
        if on_step is not None:
            on_step(t + 1, n_steps)
    return [_log(ep, tr.rows) for ep, tr in zip(episodes, trucks, strict=True)], frames


def _log(ep: Episode, rows: list) -> EpisodeLog:
    a = np.array(rows, dtype=np.float64).reshape(-1, 13)
    return EpisodeLog(ep, a[:, :3], a[:, 3], a[:, 4], a[:, 5], a[:, 6].astype(np.int64), a[:, 7].astype(np.int64),
                      a[:, 8] > 0, a[:, 9] > 0, a[:, 10] > 0, a[:, 11], a[:, 12])


# --- policies -----------------------------------------------------------------------------
def expert_policy(cams: torch.Tensor, lidar: torch.Tensor, expert: np.ndarray) -> dict[str, np.ndarray]:
    """The expert itself (pure pursuit at the true state): the reference for what a policy could do."""
    return {"steer": expert}


def constant_policy(value: float) -> Policy:
    def policy(cams: torch.Tensor, lidar: torch.Tensor, expert: np.ndarray) -> dict[str, np.ndarray]:
        return {"steer": np.full(len(expert), value)}

    return policy


def network_policy(net: torch.nn.Module) -> Policy:
    """A trained network: one batched forward per step, in eval mode; MMEN also reports its route."""
    net.eval()

    @torch.inference_mode()
    def policy(cams: torch.Tensor, lidar: torch.Tensor, expert: np.ndarray) -> dict[str, np.ndarray]:
        out = net.forward_aux(cams, lidar)
        res = {"steer": out["steer"].float().numpy()}
        if "route" in out:
            res["route"] = out["route"].numpy()
        return res

    return policy
