"""Procedural indoor worlds: floor plans in a building style (``sim/textures.py``), their lighting.

A *style* (one per dataset seed) fixes what a building looks like: ceiling height,
corridor widths, wall paints, doors, posters, floor tiles, ceiling lights. A *map*
(one per (seed, split, map index)) is a floor plan in that style: a route of
corridor legs joined by left and right turns, side openings (junctions, rooms),
box and pillar obstacles, and its own lighting. Train, val and test use disjoint
maps of one style, as the paper's "different parts of the same building".

Geometry is 2-D with heights: walls and pillars reach the ceiling, boxes are lower
than the ceiling but taller than every sensor (so no sensor sees a box top). The
free space is carved on a 0.1 m grid; walls are the grid's free/solid boundaries,
merged into long axis-aligned segments. Obstacles are separate (possibly rotated)
segments. Coordinates: x east, y north, yaw counter-clockwise from +x, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmx_bench.sim.textures import (
    _LIT_N,
    FAMILY_BOX,
    FAMILY_PILLAR,
    FAMILY_WALL,
    N_VARIANTS,
    TEX_H,
    TEX_W,
    Style,
    _box_texture,
    _ceiling_texture,
    _floor_texture,
    _light_texture,
    _pillar_texture,
    _wall_texture,
)

CELL = 0.1  # occupancy grid resolution (m)


# --- floor plans ---------------------------------------------------------------------------
_DIRS = np.array([(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)])


@dataclass
class World:
    style: Style
    # wall and obstacle segments
    p0: np.ndarray  # [S, 2] float64
    p1: np.ndarray  # [S, 2]
    normal: np.ndarray  # [S, 2] pointing into free space
    height: np.ndarray  # [S] top of the surface (ceiling for walls and pillars)
    family: np.ndarray  # [S] FAMILY_*
    u0: np.ndarray  # [S] texture coordinate at p0
    # materials: colour and reflectivity atlases, flattened, and what indexes them
    tex_rgb: np.ndarray  # [T, 3] float32: walls' materials, then floor, then ceiling
    tex_refl: np.ndarray  # [T] float32
    family_mat: np.ndarray  # [3, N_VARIANTS] material index per family and tile hash
    floor_base: int
    floor_hw: int
    floor_period: float
    ceil_base: int
    ceil_hw: int
    ceil_period: float
    # lighting: a periodic pool of light under each panel times a per-panel on/dim table
    lit: np.ndarray  # [16 L, 16 L] float32 illuminance over 16 x 16 ceiling periods
    lit_scale: float  # lit texels per metre
    tint: np.ndarray  # [3] the light's colour
    # occupancy and the expert's route
    free: np.ndarray  # [GY, GX] bool
    origin: np.ndarray  # [2] world position of cell (0, 0)'s corner
    path: np.ndarray  # [P, 2] the centre line, 0.05 m apart
    path_offset: np.ndarray  # [P] lateral offset (left positive) the expert keeps to pass obstacles
    path_width: np.ndarray  # [P] corridor width

    def is_free(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points ``[..., 2]`` lie in free space (and ``margin`` around them in x and y)."""
        ok = np.ones(xy.shape[:-1], dtype=bool)
        for dx, dy in ((0, 0), (margin, 0), (-margin, 0), (0, margin), (0, -margin)) if margin else ((0, 0),):
            ij = np.floor((xy + np.array([dx, dy]) - self.origin) / CELL).astype(np.int64)
            inside = (ij[..., 0] >= 0) & (ij[..., 1] >= 0) & (ij[..., 0] < self.free.shape[1]) & (
                ij[..., 1] < self.free.shape[0])
            ok &= inside & self.free[np.clip(ij[..., 1], 0, self.free.shape[0] - 1),
                                     np.clip(ij[..., 0], 0, self.free.shape[1] - 1)]
        return ok

    def free_at(self, x: float, y: float, margin: float = 0.0) -> bool:
        """:meth:`is_free` for one point, in plain Python: the driver asks once per step."""
        gy, gx = self.free.shape
        ox, oy = float(self.origin[0]), float(self.origin[1])
        for dx, dy in ((0, 0), (margin, 0), (-margin, 0), (0, margin), (0, -margin)) if margin else ((0, 0),):
            i, j = math.floor((x + dx - ox) / CELL), math.floor((y + dy - oy) / CELL)
            if not (0 <= i < gx and 0 <= j < gy and self.free[j, i]):
                return False
        return True


@dataclass
class _Leg:
    start: np.ndarray
    d: int  # index into _DIRS
    length: float
    width: float


def _plan_legs(rng: np.random.Generator, st: Style, target_len: float) -> list[_Leg]:
    """A self-avoiding chain of corridor legs; consecutive legs turn left, right or
    go on straight with a new width."""
    legs: list[_Leg] = []
    boxes: list[np.ndarray] = []  # inflated bounding boxes [xmin, ymin, xmax, ymax]
    p, d, total = np.zeros(2), 0, 0.0
    while total < target_len:
        for _ in range(12):
            turn = rng.choice([1, -1, 0], p=[0.42, 0.42, 0.16]) if legs else 0
            nd = (d + turn) % 4
            length, width = rng.uniform(st.leg_lo, st.leg_hi), rng.uniform(st.width_lo, st.width_hi)
            end = p + _DIRS[nd] * length
            pad = st.width_hi / 2 + 1.0
            box = np.r_[np.minimum(p, end) - pad, np.maximum(p, end) + pad]
            # the previous two legs touch this one by construction
            if all(box[0] > b[2] or box[2] < b[0] or box[1] > b[3] or box[3] < b[1] for b in boxes[:-2]):
                legs.append(_Leg(p.copy(), nd, length, width))
                boxes.append(np.r_[np.minimum(p, end) - 0.2, np.maximum(p, end) + 0.2])
                p, d, total = end, nd, total + length
                break
        else:
            break  # boxed in: the route ends here
    return legs


def _carve(free: np.ndarray, origin: np.ndarray, lo: np.ndarray, hi: np.ndarray, value: bool = True) -> None:
    i0, j0 = np.floor((lo - origin) / CELL + 1e-6).astype(int)
    i1, j1 = np.ceil((hi - origin) / CELL - 1e-6).astype(int)
    free[max(j0, 0) : max(j1, 0), max(i0, 0) : max(i1, 0)] = value


def _is_solid(free: np.ndarray, origin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    i0, j0 = np.floor((lo - origin) / CELL).astype(int)
    i1, j1 = np.ceil((hi - origin) / CELL).astype(int)
    if i0 < 0 or j0 < 0 or i1 > free.shape[1] or j1 > free.shape[0]:
        return False
    return not free[j0:j1, i0:i1].any()


def _wall_segments(free: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def _polygon_segments(centre: np.ndarray, half: np.ndarray, yaw: float, n_sides: int) -> tuple[np.ndarray, ...]:
    """Counter-clockwise polygon (a box when n_sides == 4, else a round pillar)."""
    if n_sides == 4:
        corners = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)], dtype=np.float64) * half
    else:
        a = (np.arange(n_sides) + 0.5) * 2 * np.pi / n_sides
        corners = np.stack([np.cos(a), np.sin(a)], 1) * half
    c, s = np.cos(yaw), np.sin(yaw)
    pts = centre + corners @ np.array([[c, s], [-s, c]])
    p0, p1 = pts, np.roll(pts, -1, axis=0)
    e = p1 - p0
    normal = np.stack([e[:, 1], -e[:, 0]], 1) / np.linalg.norm(e, axis=1, keepdims=True)  # outward for CCW
    return p0, p1, normal


def make_world(rng: np.random.Generator, st: Style, route_len: float = 120.0) -> World:
    legs = _plan_legs(rng, st, route_len)
    corners = np.array([leg.start for leg in legs] + [legs[-1].start + _DIRS[legs[-1].d] * legs[-1].length])
    lo, hi = corners.min(0) - 12.0, corners.max(0) + 12.0
    origin = np.floor(lo / CELL) * CELL
    free = np.zeros((int(np.ceil((hi[1] - origin[1]) / CELL)), int(np.ceil((hi[0] - origin[0]) / CELL))), dtype=bool)

    # carve each leg, extended through its corners by the neighbours' half widths
    for i, leg in enumerate(legs):
        d = _DIRS[leg.d]
        back = legs[i - 1].width / 2 if i else 1.0
        fwd = legs[i + 1].width / 2 if i + 1 < len(legs) else 1.5
        a, b = leg.start - d * back, leg.start + d * (leg.length + fwd)
        side = np.abs(d[::-1]) * leg.width / 2
        _carve(free, origin, np.minimum(a, b) - side, np.maximum(a, b) + side)

    # the centre line, dense, with each point's width
    pts, widths = [], []
    for leg in legs:
        s = np.arange(0.0, leg.length, 0.05)
        pts.append(leg.start + _DIRS[leg.d] * s[:, None])
        widths.append(np.full(s.shape, leg.width))
    path, path_width = np.concatenate(pts), np.concatenate(widths)
    offset = np.zeros(len(path))
    leg_first = np.cumsum([0] + [len(p) for p in pts])

    # side openings: junction stubs and rooms, only where the rock is solid (no see-through)
    for leg in legs:
        d, left = _DIRS[leg.d], _DIRS[(leg.d + 1) % 4]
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
            if _is_solid(free, origin, np.minimum(qa, qb), np.maximum(qa, qb)):
                _carve(free, origin, np.minimum(a, b), np.maximum(a, b))

    # obstacles: boxes (lower than the ceiling) and pillars; the expert passes on the wider side
    # walls come from the grid before obstacles are carved into it (for collisions only)
    wp0, wp1, wn = _wall_segments(free, origin)
    p0s, p1s, nrm, hgt, fam = [], [], [], [], []
    for i, leg in enumerate(legs):
        d, left = _DIRS[leg.d], _DIRS[(leg.d + 1) % 4]
        last = -10.0
        for s in np.sort(rng.uniform(2.5, leg.length - 2.5, rng.poisson(leg.length / 6.0))) if leg.length > 5.5 else []:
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
            a, b, n = _polygon_segments(centre, half, yaw, 4 if kind != "round" else 8)
            p0s.append(a); p1s.append(b); nrm.append(n)  # noqa: E702
            hgt.append(np.full(len(a), rng.uniform(0.55, 1.0) if kind == "box" else st.ceiling_h))
            fam.append(np.full(len(a), FAMILY_BOX if kind == "box" else FAMILY_PILLAR))
            _carve(free, origin, centre - extent * 0.8, centre + extent * 0.8, value=False)
            # offset envelope: ramp in over 2 m, hold past the obstacle, ramp out over 1.8 m
            k = np.arange(leg_first[i], leg_first[i + 1])
            ds = (k - leg_first[i]) * 0.05 - s
            env = np.clip(np.minimum((ds + 2.6) / 2.0, (extent + 1.8 - ds) / 1.8), 0.0, 1.0)
            env = env * env * (3 - 2 * env)  # smoothstep: a human eases in and out
            offset[k] = np.where(env > 0, target * env, offset[k])
            last = s

    obst = np.concatenate(p0s) if p0s else np.zeros((0, 2))
    tdir = (wp1 - wp0) / np.linalg.norm(wp1 - wp0, axis=1, keepdims=True)
    seg_p0 = np.concatenate([wp0, obst])
    seg_p1 = np.concatenate([wp1, np.concatenate(p1s) if p1s else np.zeros((0, 2))])
    seg_n = np.concatenate([wn, np.concatenate(nrm) if nrm else np.zeros((0, 2))])
    seg_h = np.concatenate([np.full(len(wp0), st.ceiling_h), np.concatenate(hgt) if hgt else np.zeros(0)])
    seg_f = np.concatenate([np.full(len(wp0), FAMILY_WALL), np.concatenate(fam) if fam else np.zeros(0)])
    u0 = np.concatenate([(wp0 * tdir).sum(1), rng.uniform(0, 3, len(obst))])

    # materials of this map: the wing's paint, door/poster variants, boxes, a pillar
    paint = st.wall_paints[rng.integers(len(st.wall_paints))]
    kinds = ["plain", "plain", "door", "poster", "board", "door"]
    mats = [_wall_texture(rng, st, paint, k) for k in kinds]
    mats += [_box_texture(rng), _box_texture(rng), _pillar_texture(rng, st)]
    wall_p = np.array([1 - st.door_rate - st.poster_rate, 0, st.door_rate * 0.6, st.poster_rate * 0.6,
                       st.poster_rate * 0.4, st.door_rate * 0.4])
    wall_p = wall_p / wall_p.sum()
    family_mat = np.stack([rng.choice(6, N_VARIANTS, p=wall_p), rng.choice([6, 7], N_VARIANTS),
                           np.full(N_VARIANTS, 8)])
    frgb, frefl, fper = _floor_texture(rng, st)
    crgb, crefl, cper, lcentre = _ceiling_texture(rng, st)
    tex_rgb = np.concatenate([m[0].reshape(-1, 3) for m in mats] + [frgb.reshape(-1, 3), crgb.reshape(-1, 3)])
    tex_refl = np.concatenate([m[1].ravel() for m in mats] + [frefl.ravel(), crefl.ravel()])
    floor_base = len(mats) * TEX_H * TEX_W
    # lighting: pools under each panel, some panels dim or off, a per-map level and ambient share
    onoff = np.where(rng.uniform(size=(16, 16)) < rng.uniform(0.0, 0.25), rng.uniform(0.2, 0.6), 1.0)
    ambient, gain = rng.uniform(0.3, 0.55), rng.uniform(0.7, 1.25)
    pools = np.tile(_light_texture(st, cper, lcentre, _LIT_N), (16, 16))
    lit = gain * (ambient + (1 - ambient) * pools * np.repeat(np.repeat(onoff, _LIT_N, 0), _LIT_N, 1))

    return World(
        style=st, p0=seg_p0, p1=seg_p1, normal=seg_n, height=seg_h, family=seg_f.astype(np.int64), u0=u0,
        tex_rgb=tex_rgb.astype(np.float32), tex_refl=tex_refl.astype(np.float32), family_mat=family_mat,
        floor_base=floor_base, floor_hw=frgb.shape[0], floor_period=fper,
        ceil_base=floor_base + frgb.shape[0] * frgb.shape[1], ceil_hw=crgb.shape[0], ceil_period=cper,
        lit=lit.astype(np.float32), lit_scale=_LIT_N / cper,
        tint=(1.0 + rng.uniform(-0.06, 0.06, 3)).astype(np.float32) * st.light,
        free=free, origin=origin, path=path, path_offset=offset, path_width=path_width,
    )
