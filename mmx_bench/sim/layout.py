"""A map's floor plan: a chain of corridor legs carved into a 0.1 m occupancy grid, side openings
(junction stubs and rooms), and box and pillar obstacles with the expert's offset around them.

Walls are the grid's free/solid boundaries, merged into long axis-aligned segments; obstacles are
separate (possibly rotated) segments. Coordinates: x east, y north, yaw counter-clockwise from +x, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmx_bench.sim.textures import FAMILY_BOX, FAMILY_PILLAR, Style


def rotate(xy: np.ndarray, yaw: float) -> np.ndarray:
    """Points or directions ``[..., 2]`` turned by ``yaw`` (counter-clockwise).

    Written out rather than as a matrix product: ``@`` goes to BLAS, whose kernels (chosen per CPU)
    round differently, and the same seed must simulate the same bytes on every machine.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([x * c - y * s, x * s + y * c], axis=-1)


CELL = 0.1  # occupancy grid resolution (m)
DIRS = np.array([(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)])  # a leg's direction: east, north, west, south


@dataclass
class Leg:
    start: np.ndarray
    d: int  # index into DIRS
    length: float
    width: float


def plan_legs(rng: np.random.Generator, st: Style, target_len: float) -> list[Leg]:
    """A self-avoiding chain of corridor legs; consecutive legs turn left, right or
    go on straight with a new width."""
    legs: list[Leg] = []
    boxes: list[np.ndarray] = []  # inflated bounding boxes [xmin, ymin, xmax, ymax]
    p, d, total = np.zeros(2), 0, 0.0
    while total < target_len:
        for _ in range(12):
            turn = rng.choice([1, -1, 0], p=[0.42, 0.42, 0.16]) if legs else 0
            nd = (d + turn) % 4
            length, width = rng.uniform(st.leg_lo, st.leg_hi), rng.uniform(st.width_lo, st.width_hi)
            end = p + DIRS[nd] * length
            pad = st.width_hi / 2 + 1.0
            box = np.r_[np.minimum(p, end) - pad, np.maximum(p, end) + pad]
            # the previous two legs touch this one by construction
            if all(box[0] > b[2] or box[2] < b[0] or box[1] > b[3] or box[3] < b[1] for b in boxes[:-2]):
                legs.append(Leg(p.copy(), nd, length, width))
                boxes.append(np.r_[np.minimum(p, end) - 0.2, np.maximum(p, end) + 0.2])
                p, d, total = end, nd, total + length
                break
        else:
            break  # boxed in: the route ends here
    return legs


def carve(free: np.ndarray, origin: np.ndarray, lo: np.ndarray, hi: np.ndarray, value: bool = True) -> None:
    i0, j0 = np.floor((lo - origin) / CELL + 1e-6).astype(int)
    i1, j1 = np.ceil((hi - origin) / CELL - 1e-6).astype(int)
    free[max(j0, 0) : max(j1, 0), max(i0, 0) : max(i1, 0)] = value


def is_solid(free: np.ndarray, origin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    i0, j0 = np.floor((lo - origin) / CELL).astype(int)
    i1, j1 = np.ceil((hi - origin) / CELL).astype(int)
    if i0 < 0 or j0 < 0 or i1 > free.shape[1] or j1 > free.shape[0]:
        return False
    return not free[j0:j1, i0:i1].any()


def wall_segments(free: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Free/solid boundaries of the grid as merged axis-aligned segments with normals."""
    p0s, p1s, ns = [], [], []
    pad = np.pad(free, 1, constant_values=False)
    for axis in (0, 1):  # 0: boundaries between rows (walls along x), 1: between columns
        a = pad if axis == 0 else pad.T
        lower, upper = a[:-1], a[1:]  # cells on either side of boundary line k
        for facing, mask in ((-1.0, lower & ~upper), (1.0, upper & ~lower)):
            rows, = np.nonzero(mask.any(axis=1))
            for k in rows:
                m = np.r_[False, mask[k], False].astype(np.int8)
                edges = np.flatnonzero(np.diff(m))
                starts, ends = edges[::2], edges[1::2]
                line = origin[1 - axis] + k * CELL  # boundary k lies between original rows k-1 and k
                along = origin[axis] + (np.stack([starts, ends], 1) - 1) * CELL
                for s0, s1 in along:
                    if axis == 0:
                        p0s.append((s0, line)); p1s.append((s1, line)); ns.append((0.0, facing))  # noqa: E702
                    else:
                        p0s.append((line, s0)); p1s.append((line, s1)); ns.append((facing, 0.0))  # noqa: E702
    return np.array(p0s, dtype=np.float64), np.array(p1s, dtype=np.float64), np.array(ns, dtype=np.float64)


def polygon_segments(centre: np.ndarray, half: np.ndarray, yaw: float, n_sides: int) -> tuple[np.ndarray, ...]:
    """Counter-clockwise polygon (a box when n_sides == 4, else a round pillar)."""
    if n_sides == 4:
        corners = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)], dtype=np.float64) * half
    else:
        a = (np.arange(n_sides) + 0.5) * 2 * np.pi / n_sides
        corners = np.stack([np.cos(a), np.sin(a)], 1) * half
    pts = centre + rotate(corners, yaw)
    p0, p1 = pts, np.roll(pts, -1, axis=0)
    e = p1 - p0
    normal = np.stack([e[:, 1], -e[:, 0]], 1) / np.linalg.norm(e, axis=1, keepdims=True)  # outward for CCW
    return p0, p1, normal


def carve_legs(legs: list[Leg]) -> tuple[np.ndarray, np.ndarray]:
    """The occupancy grid (True = free) with each leg carved, extended through its corners by the neighbours'
    half widths, and the grid's origin."""
    corners = np.array([leg.start for leg in legs] + [legs[-1].start + DIRS[legs[-1].d] * legs[-1].length])
    lo, hi = corners.min(0) - 12.0, corners.max(0) + 12.0
    origin = np.floor(lo / CELL) * CELL
    free = np.zeros((int(np.ceil((hi[1] - origin[1]) / CELL)), int(np.ceil((hi[0] - origin[0]) / CELL))), dtype=bool)
    for i, leg in enumerate(legs):
        d = DIRS[leg.d]
        back = legs[i - 1].width / 2 if i else 1.0
        fwd = legs[i + 1].width / 2 if i + 1 < len(legs) else 1.5
        a, b = leg.start - d * back, leg.start + d * (leg.length + fwd)
        side = np.abs(d[::-1]) * leg.width / 2
        carve(free, origin, np.minimum(a, b) - side, np.maximum(a, b) + side)
    return free, origin


def centre_line(legs: list[Leg]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The centre line every 5 cm, each point's corridor width, and the index of each leg's first point."""
    pts, widths = [], []
    for leg in legs:
        s = np.arange(0.0, leg.length, 0.05)
        pts.append(leg.start + DIRS[leg.d] * s[:, None])
        widths.append(np.full(s.shape, leg.width))
    return np.concatenate(pts), np.concatenate(widths), np.cumsum([0] + [len(p) for p in pts])


def carve_openings(rng: np.random.Generator, legs: list[Leg], free: np.ndarray, origin: np.ndarray) -> None:
    """Side openings, junction stubs and rooms, carved only where the rock around them is solid (no see-through)."""
    for leg in legs:
        d, left = DIRS[leg.d], DIRS[(leg.d + 1) % 4]
        for _ in range(rng.poisson(leg.length / 6.0)):
            s = rng.uniform(1.5, max(leg.length - 2.5, 1.6))
            room = rng.uniform() < 0.3
            wdt = rng.uniform(3.0, 6.0) if room else rng.uniform(1.2, 2.4)
            depth = rng.uniform(2.5, 5.0) if room else rng.uniform(1.5, 6.0)
            sign = rng.choice([-1.0, 1.0])
            c0 = leg.start + d * s + left * sign * leg.width / 2
            a, b = c0 - d * wdt / 2, c0 + d * wdt / 2 + left * sign * depth
            out = left * sign
            # solid rock 0.6 m around the opening, from just beyond the wall outwards
            qa, qb = c0 + out * 0.15 - d * (wdt / 2 + 0.6), c0 + d * (wdt / 2 + 0.6) + out * (depth + 0.6)
            if is_solid(free, origin, np.minimum(qa, qb), np.maximum(qa, qb)):
                carve(free, origin, np.minimum(a, b), np.maximum(a, b))


def place_obstacles(rng: np.random.Generator, st: Style, legs: list[Leg], free: np.ndarray, origin: np.ndarray,
                     leg_first: np.ndarray, n_path: int) -> tuple[tuple[list[np.ndarray], ...], np.ndarray]:
    """Boxes (lower than the ceiling) and pillars on the legs, each leaving the truck a gap on its wider side, as
    (p0, p1, normal, height, family) segment lists, and the expert's lateral offset along the centre line (it eases
    over to that side and back). Each obstacle is also marked occupied in ``free``."""
    p0s, p1s, nrm, hgt, fam = [], [], [], [], []
    offset = np.zeros(n_path)
    for i, leg in enumerate(legs):
        d, left = DIRS[leg.d], DIRS[(leg.d + 1) % 4]
        last = -10.0
        m = st.obstacle_margin_m  # the defaults (5.5, 2.5, 6) draw exactly what the constants of version 5 did
        placed = leg.length > max(st.obstacle_min_leg_m, 2 * m)
        along = rng.uniform(m, leg.length - m, rng.poisson(leg.length / st.obstacle_every_m)) if placed else []
        for s in np.sort(along):
            if s - last < 4.0:
                continue
            kind = rng.choice(["box", "pillar", "round"], p=[0.55, 0.25, 0.2])
            half = rng.uniform(0.2, 0.4, 2) if kind == "box" else np.full(2, rng.uniform(0.15, 0.25))
            yaw = leg.d * np.pi / 2 + (rng.uniform(-0.35, 0.35) if kind == "box" else 0.0)
            extent = float(np.hypot(*half)) if kind == "box" else float(half[0] * np.sqrt(2))
            gap = 0.95  # the truck (0.35 m wide) needs this much to pass
            room = leg.width - 2 * extent - gap
            if room < 0:
                continue
            lat = rng.uniform(-leg.width / 2 + extent, leg.width / 2 - extent)  # obstacle centre, left positive
            lgap, rgap = leg.width / 2 - (lat + extent), (lat - extent) + leg.width / 2
            if max(lgap, rgap) < gap:
                continue
            target = (lat + extent + leg.width / 2) / 2 if lgap >= rgap else (lat - extent - leg.width / 2) / 2
            centre = leg.start + d * s + left * lat
            a, b, n = polygon_segments(centre, half, yaw, 4 if kind != "round" else 8)
            p0s.append(a); p1s.append(b); nrm.append(n)  # noqa: E702
            hgt.append(np.full(len(a), rng.uniform(0.55, 1.0) if kind == "box" else st.ceiling_h))
            fam.append(np.full(len(a), FAMILY_BOX if kind == "box" else FAMILY_PILLAR))
            carve(free, origin, centre - extent * 0.8, centre + extent * 0.8, value=False)
            # offset envelope: ramp in over 2 m, hold past the obstacle, ramp out over 1.8 m
            k = np.arange(leg_first[i], leg_first[i + 1])
            ds = (k - leg_first[i]) * 0.05 - s
            env = np.clip(np.minimum((ds + 2.6) / 2.0, (extent + 1.8 - ds) / 1.8), 0.0, 1.0)
            env = env * env * (3 - 2 * env)  # smoothstep: a human eases in and out
            offset[k] = np.where(env > 0, target * env, offset[k])
            last = s
    return (p0s, p1s, nrm, hgt, fam), offset
