"""The expert alone in closed loop, without rendering (seconds for a profile's maps): how often its own
habits trigger an intervention, and where. ``mmx-bench data expert-drive`` prints it, so a change to the
world or the driver can be checked before a dataset is simulated (docs/calibration.md, round 5).

The expert needs no frame, so these logs are :func:`run_episodes` with ``expert_policy``, step for step
(a test), at a small part of its cost.
"""

from __future__ import annotations

import math
from collections import Counter

from mmx_bench.config import DriveConfig, SimConfig
from mmx_bench.drive.episodes import END_OF_ROUTE_M, DriveMap, Episode, EpisodeLog, _log, _on_path, _step, _Truck
from mmx_bench.sim.route import PATH_DS
from mmx_bench.sim.truck import HZ, rig

NEAR_OBSTACLE_M = 0.5  # an intervention "at an obstacle": an obstacle's offset shifts the path this close
PAST_CORNER_M, CORNER_DEG = 2.5, 20.0  # "past a corner": the path turned this much in this distance behind


def expert_logs(maps: list[DriveMap], episodes: list[Episode], cfg: DriveConfig,
                habits: SimConfig) -> list[EpisodeLog]:
    """Each episode driven by the expert (its demand at the true state), as ``run_episodes`` logs it."""
    logs = []
    for ep in episodes:
        dm = maps[ep.map_index]
        r = dm.route
        tr = _Truck(*_on_path(r, ep.start, ep.lat, ep.dyaw), idx=ep.start)
        for t in range(round(cfg.duration_s * HZ)):
            rx, ry = rig(tr.bx, tr.by, tr.yaw)
            e = r.demand(tr.idx, tr.bx, tr.by, tr.yaw, rx, ry, tr.u, dm.speed_map, habits)
            tr.rows.append(_step(tr, dm, cfg, habits, e, e, (rx, ry, tr.yaw), -1, int(ep.schedule.case[t])))
            if tr.idx >= r.n - int(END_OF_ROUTE_M / PATH_DS):
                break
        logs.append(_log(ep, tr.rows))
    return logs


def where_it_intervened(maps: list[DriveMap], logs: list[EpisodeLog]) -> Counter[str]:
    """Every intervention of ``logs`` by place: "at an obstacle", "past a corner", "both" or "elsewhere"."""
    out: Counter[str] = Counter()
    near, behind = int(NEAR_OBSTACLE_M / PATH_DS), int(PAST_CORNER_M / PATH_DS)
    for g in logs:
        r = maps[g.episode.map_index].route
        idx = g.episode.start
        for t, (x, y) in enumerate(g.after):
            idx = r.nearest(idx, float(x), float(y))
            if not g.intervention[t]:
                continue
            obstacle = r.obstacle_between(idx - near, idx + near)
            back = max(idx - behind, 0)
            corner = abs((r.head[idx] - r.head[back] + math.pi) % (2 * math.pi) - math.pi) > math.radians(CORNER_DEG)
            out["both" if obstacle and corner else "at an obstacle" if obstacle else
                "past a corner" if corner else "elsewhere"] += 1
    return out


def least_clearance(maps: list[DriveMap], logs: list[EpisodeLog]) -> float:
    """The closest (m) any step took the rig to a wall or obstacle."""
    return min((maps[g.episode.map_index].clearance_at(float(x), float(y)) for g in logs for x, y in g.after),
               default=math.inf)
