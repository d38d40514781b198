"""The expert's steering on a map (``mmx_bench/sim/route.py``): the obstacle index, the tolerated offset near
obstacles, and the planning expert's choice of line."""

from __future__ import annotations

import numpy as np

from mmx_bench.config import SimConfig
from mmx_bench.sim import textures, world
from mmx_bench.sim.route import Route
from mmx_bench.sim.truck import RIG_AHEAD, truck_speed


def test_near_an_obstacle_the_expert_may_aim_at_the_gap_itself() -> None:
    w = world.make_world(np.random.default_rng(5), textures.make_style(np.random.default_rng(0)), 120.0)
    r = Route(w)
    shifted = np.flatnonzero(w.path_offset != 0)
    assert len(shifted) > 0  # this map has obstacles
    rng = np.random.default_rng(0)
    for lo, hi in rng.integers(-20, r.n + 20, (200, 2)):
        assert r.obstacle_between(lo, hi) == bool(((shifted >= lo) & (shifted <= hi)).any())
    keep, attend = SimConfig(), SimConfig(tolerance_near_obstacles=0.0)

    def demands(idx: int) -> tuple[float, float]:
        # the rig 0.2 m left of the path, heading along it: a tolerated offset
        (px, py), h = r.ref_xy[idx], r.head[idx]
        rx, ry = px - 0.2 * np.sin(h), py + 0.2 * np.cos(h)
        bx, by = rx - RIG_AHEAD * np.cos(h), ry - RIG_AHEAD * np.sin(h)
        return tuple(r.pursuit(idx, bx, by, h, rx, ry, 1.0, habits) for habits in (keep, attend))

    at, away = int(shifted[len(shifted) // 2]), int(np.argmax(np.abs(np.arange(r.n) - shifted[:, None]).min(0)))
    a, b = demands(at)
    assert a != b  # passing the obstacle: the expert gives up the offset
    a, b = demands(away)
    assert a == b  # far from any obstacle the share changes nothing
    assert SimConfig().tolerance_near_obstacles == 1.0  # round 5's labels: the whole tolerance everywhere


def test_a_planning_expert_takes_the_first_line_it_foresees_to_keep_clear(monkeypatch) -> None:
    w = world.make_world(np.random.default_rng(5), textures.make_style(np.random.default_rng(0)), 120.0)
    r = Route(w)
    k = r.n // 2
    (px, py), h = r.ref_xy[k], r.head[k]
    state = (k, px - RIG_AHEAD * np.cos(h), py - RIG_AHEAD * np.sin(h), h, px, py, 0.0, 1.2)
    plan = SimConfig(plan_horizon_s=3.2)

    def on_line(shift: float) -> float:
        return r.pursuit(*state[:6], truck_speed(1.2, 0.0), plan, shift)

    assert r.demand(*state, SimConfig()) == on_line(0.0)  # no planning: pure pursuit on the path
    steps = round(3.2 * 5)
    clear = {0.0: 3, 0.15: 9, -0.15: steps, 0.3: steps}  # steps each line keeps 0.45 m; the others none
    monkeypatch.setattr(Route, "_steps_clear", lambda self, *a: clear.get(a[-2], 0))
    assert r.demand(*state, plan) == on_line(-0.15) != on_line(0.0)  # the first that keeps clear throughout
    clear = {0.0: 3, 0.3: 7, -0.45: 11, -0.6: 11}
    assert r.demand(*state, plan) == on_line(-0.45)  # none does: the first of those that keep clear longest
