"""2-D ray casting against a world's wall and obstacle segments: which segments a forward ray can hit first,
and the first tall (wall, pillar) and low (box) hit of each ray, vectorised over rays and segments."""

from __future__ import annotations

import numpy as np

from mmx_bench.sim.world import World


def visible_segments(w: World, o: np.ndarray, yaw: float, max_range: float) -> np.ndarray:
    """Indices of segments that can be the first hit of a forward ray from ``o``:
    front-facing, within range, not entirely behind."""
    c, s = np.cos(yaw), np.sin(yaw)
    x0, y0, x1, y1 = w.p0[:, 0] - o[0], w.p0[:, 1] - o[1], w.p1[:, 0] - o[0], w.p1[:, 1] - o[1]
    facing = -(w.normal[:, 0] * x0 + w.normal[:, 1] * y0) > 1e-9
    ahead = (x0 * c + y0 * s > -1e-6) | (x1 * c + y1 * s > -1e-6)
    ex, ey = x1 - x0, y1 - y0
    lam = np.minimum(np.maximum(-(x0 * ex + y0 * ey) / np.maximum(ex * ex + ey * ey, 1e-12), 0.0), 1.0)
    near = np.hypot(x0 + lam * ex, y0 + lam * ey) < max_range  # the segment's closest point
    return np.flatnonzero(facing & ahead & near)


def _first_hit(w: World, o: np.ndarray, dirs: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Nearest hit of rays ``dirs [R, 2]`` among ``segs``: ray parameter (inf if none),
    segment (-1 if none) and texture coordinate along the segment."""
    n = len(dirs)
    if not len(segs):
        return np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n)
    p0, e = w.p0[segs] - o, w.p1[segs] - w.p0[segs]
    dx, dy = dirs[:, 0:1], dirs[:, 1:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / (dx * e[:, 1] - dy * e[:, 0])
        t = (p0[:, 0] * e[:, 1] - p0[:, 1] * e[:, 0]) * inv
        lam = (p0[:, 0] * dy - p0[:, 1] * dx) * inv
        t[~((t > 1e-6) & (lam >= 0) & (lam <= 1))] = np.inf  # also NaN from parallel rays
    k = t.argmin(1)
    rows = np.arange(n)
    tk = t[rows, k]
    ok = np.isfinite(tk)
    u = lam[rows, k] * np.hypot(e[k, 0], e[k, 1]) + w.u0[segs[k]]
    return tk, np.where(ok, segs[k], -1), np.where(ok, u, 0.0)


def cast(w: World, o: np.ndarray, dirs: np.ndarray, segs: np.ndarray) -> dict[str, np.ndarray]:
    """First tall (wall, pillar) and first low (box) hit of 2-D rays ``dirs [R, 2]``.

    Returns ray parameters ``t_tall``, ``t_low`` (inf if none), the segment hit
    (-1 if none), the low hit's top height and the texture coordinate along the segment.
    """
    tall = w.height[segs] >= w.style.ceiling_h - 1e-6
    out = {}
    for name, ss in (("tall", segs[tall]), ("low", segs[~tall])):  # casting each set alone is cheaper
        out[f"t_{name}"], out[f"seg_{name}"], out[f"u_{name}"] = _first_hit(w, o, dirs, ss)
    out["h_low"] = np.where(out["seg_low"] >= 0, w.height[out["seg_low"]], 0.0)
    return out
