"""Failure schedules for closed-loop episodes: which case (docs/design.md section 2) holds at each step.

Whole-episode schedules ``case0`` .. ``case5`` keep one case from start to end (case 1 disables one
camera, or none, drawn once per episode); a ``mixed`` schedule draws a new case, different from the
last, every ``mixed_lo_s`` .. ``mixed_hi_s`` seconds. A schedule depends only on the drive seed, the
map and the start, never on the network, so every network faces the same failures at the same times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmx_bench.sensors import CASES, N_CAMS, NO_CAMERA

WHOLE = tuple(f"case{c}" for c in sorted(CASES))
SCHEDULES = (*WHOLE, "mixed")


@dataclass(frozen=True)
class Schedule:
    name: str  # case0 .. case5 or mixed
    case: np.ndarray  # int64 [T]: the failure case at each step
    cam_off: np.ndarray  # int64 [T]: case 1's disabled camera (0..2) or NO_CAMERA; NO_CAMERA in other cases


def _cam_draw(rng: np.random.Generator) -> int:
    # case 1: one of {none, left, center, right}, as the offline evaluation draws it
    return int(rng.integers(-1, N_CAMS))


def make_schedule(name: str, n_steps: int, hz: float, rng: np.random.Generator,
                  mixed_s: tuple[float, float] = (4.0, 8.0)) -> Schedule:
    """The schedule ``name`` over ``n_steps`` steps at ``hz``; ``rng`` is this episode's own stream."""
    if name not in SCHEDULES:
        raise ValueError(f"failure schedule {name!r}: expected one of {', '.join(SCHEDULES)}")
    lo, hi = mixed_s
    if not 0 < lo <= hi:
        raise ValueError(f"mixed schedule segments {lo}..{hi} s: expected 0 < lo <= hi")
    case = np.zeros(n_steps, np.int64)
    cam = np.full(n_steps, NO_CAMERA, np.int64)
    if name != "mixed":
        c = int(name.removeprefix("case"))
        case[:] = c
        if c == 1:
            cam[:] = _cam_draw(rng)
        return Schedule(name, case, cam)
    t, last = 0, -1
    while t < n_steps:
        n = max(1, round(rng.uniform(lo, hi) * hz))
        c = int(rng.choice([k for k in sorted(CASES) if k != last]))
        case[t:t + n] = c
        if c == 1:
            cam[t:t + n] = _cam_draw(rng)
        t, last = t + n, c
    return Schedule(name, case, cam)
