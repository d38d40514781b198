"""What an episode's log says about its driver (docs/design.md section 8b).

autonomy = 1 - interventions x takeover_s / duration_s (PilotNet's measure, with our takeover time);
interventions per 100 m; collisions (contacts with a wall or obstacle); the mean absolute lateral
offset from the reference path while the policy had the wheel.
"""

from __future__ import annotations

import numpy as np

from mmx_bench.drive.episodes import EpisodeLog
from mmx_bench.sensors import CASES
from mmx_bench.sim.truck import DT


def episode_metrics(log: EpisodeLog, takeover_s: float, mask: np.ndarray | None = None) -> dict[str, float]:
    """The measures of one episode, or of its steps under ``mask`` (e.g. the steps of one case)."""
    m = np.ones(len(log.speed), bool) if mask is None else mask
    duration = float(m.sum() * DT)
    distance = float((log.speed[m] * DT).sum())
    interventions = int(log.intervention[m].sum())
    auto = m & log.autonomous
    return {
        "duration_s": duration,
        "distance_m": distance,
        "interventions": interventions,
        "collisions": int(log.collision[m].sum()),
        "autonomy": 1.0 - interventions * takeover_s / duration if duration > 0 else float("nan"),
        "mean_abs_offset_m": float(np.abs(log.offset[auto]).mean()) if auto.any() else float("nan"),
    }


def summarise(logs: list[EpisodeLog], takeover_s: float) -> dict[str, float]:
    """Mean and std of autonomy over episodes, interventions per 100 m over the distance they drove
    together, the collisions they had, their mean offset; and, for schedules that mix cases, the same
    but autonomy per case (``<measure>_case<c>``) over the steps when that case held (an intervention
    counts for the case in which it happened)."""
    per = [episode_metrics(g, takeover_s) for g in logs]
    out = _pool(per)
    out["episodes"] = float(len(logs))
    cases = sorted({int(c) for g in logs for c in np.unique(g.case)})
    if len(cases) > 1:
        for c in sorted(CASES):
            part = [episode_metrics(g, takeover_s, g.case == c) for g in logs if (g.case == c).any()]
            if part:
                # no autonomy per case: a takeover started in one case runs on into the next
                out |= {f"{k}_case{c}": v for k, v in _pool(part).items() if not k.startswith("autonomy")}
    return out


def _pool(per: list[dict[str, float]]) -> dict[str, float]:
    auto = np.array([p["autonomy"] for p in per], dtype=np.float64)
    off = np.array([p["mean_abs_offset_m"] for p in per], dtype=np.float64)
    dist = sum(p["distance_m"] for p in per)
    n_int = sum(p["interventions"] for p in per)
    return {
        "autonomy_mean": float(np.nanmean(auto)) if np.isfinite(auto).any() else float("nan"),
        "autonomy_std": float(np.nanstd(auto)) if np.isfinite(auto).any() else float("nan"),
        "interventions_per_100m": 100.0 * n_int / dist if dist > 0 else float("nan"),
        "interventions": float(n_int),
        "collisions": float(sum(p["collisions"] for p in per)),
        "mean_abs_offset_m": float(np.nanmean(off)) if np.isfinite(off).any() else float("nan"),
        "distance_m": dist,
        "duration_s": sum(p["duration_s"] for p in per),
    }
