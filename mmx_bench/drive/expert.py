"""The expert alone in closed loop, without rendering (seconds for a profile's maps): how often its own
habits trigger an intervention, and where. ``mmx-bench data expert-drive`` prints it, so a change to the
world or the driver can be checked before a dataset is simulated (docs/calibration.md, round 5).

The expert needs no frame, so these are :func:`run_episodes`' logs with ``expert_policy`` and nothing
rendered: the same logs step for step (a test), at a small part of the cost.
"""

from __future__ import annotations

import math
from collections import Counter

from mmx_bench.config import DriveConfig, SimConfig
from mmx_bench.drive.episodes import DriveMap, Episode, EpisodeLog, run_episodes
from mmx_bench.drive.policies import expert_policy
from mmx_bench.sim.route import PATH_DS

NEAR_OBSTACLE_M = 0.5  # an intervention "at an obstacle": an obstacle's offset shifts the path this close
PAST_CORNER_M, CORNER_DEG = 2.5, 20.0  # "past a corner": the path turned this much in this distance behind


def expert_logs(maps: list[DriveMap], episodes: list[Episode], cfg: DriveConfig,
                habits: SimConfig) -> list[EpisodeLog]:
    """Each episode driven by the expert (its demand at the true state), without rendering a frame."""
    return run_episodes(expert_policy, maps, episodes, cfg, habits, render=False)[0]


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
