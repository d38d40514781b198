"""Figures of closed-loop episodes: a trajectory on its map, and MMEN's choice against the failures.

Both read the step logs that ``mmx_bench.drive.run`` saves (``episodes_<family>.npz``), so the drive
runs log them as artifacts and ``make drive`` draws the composites from MLflow.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mmx_bench.sensors import CASES, SENSOR_NAMES
from mmx_bench.sim.truck import DT
from mmx_bench.sim.world import World

if TYPE_CHECKING:
    from matplotlib.axes import Axes

CASE_COLOURS = ("#1b9e77", "#7570b3", "#d95f02", "#e7298a", "#66a61e", "#e6ab02")  # case 0 .. 5


def episode(npz: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    """The per-step arrays of episode ``i`` of a saved log."""
    m = npz["episode"] == i
    return {k: v[m] for k, v in npz.items() if k not in ("episode", "map_index", "schedule")}


def plot_trajectory(ax: Axes, world: World, ep: dict[str, np.ndarray], title: str) -> None:
    """The map's walls, the expert's path, the truck's track coloured by case, interventions as crosses."""
    for a, b in zip(world.p0, world.p1, strict=True):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="0.3", lw=0.6)
    xy = ep["pose"][:, :2]
    lo, hi = xy.min(0) - 2.0, xy.max(0) + 2.0
    near = np.all((world.path >= lo) & (world.path <= hi), 1)
    ax.plot(world.path[near, 0], world.path[near, 1], color="0.75", lw=1.0, ls="--")
    for c in sorted(CASES):
        m = ep["case"] == c
        if m.any():
            ax.scatter(xy[m, 0], xy[m, 1], s=4, color=CASE_COLOURS[c], label=f"case {c}")
    k = ep["intervention"].astype(bool)
    at = ep["after"][k]  # where the command that needed the intervention took the truck
    ax.scatter(at[:, 0], at[:, 1], marker="x", s=40, color="red", label="intervention", zorder=5)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def plot_gate(ax_case: Axes, ax_route: Axes, ep: dict[str, np.ndarray], title: str) -> None:
    """The failure case over time (top) and the sensor MMEN's main gate chose (bottom)."""
    t = np.arange(len(ep["case"])) * DT
    ax_case.step(t, ep["case"], where="post", color="black")
    ax_case.set_yticks(sorted(CASES))
    ax_case.set_ylabel("case", fontsize=8)
    ax_case.set_title(title, fontsize=9)
    route = ep["route"].astype(float)
    route[route < 0] = np.nan
    ax_route.step(t, route, where="post", color="tab:blue")
    ax_route.set_yticks(range(len(SENSOR_NAMES)), SENSOR_NAMES)
    k = ep["intervention"].astype(bool)
    for ax in (ax_case, ax_route):
        for x in t[k]:
            ax.axvline(x, color="red", lw=0.8, alpha=0.7)
    ax_route.set_xlabel("time (s); red: interventions", fontsize=8)
