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

from mmx_bench.sim.layout import (
    CELL,
    carve_legs,
    carve_openings,
    centre_line,
    place_obstacles,
    plan_legs,
    wall_segments,
)
from mmx_bench.sim.textures import (
    _LIT_N,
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

__all__ = ["CELL", "World", "make_world"]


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

    def free_at(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether a point lies in free space (and ``margin`` around it in x and y); plain Python, as the
        driver asks once per step."""
        gy, gx = self.free.shape
        ox, oy = float(self.origin[0]), float(self.origin[1])
        for dx, dy in ((0, 0), (margin, 0), (-margin, 0), (0, margin), (0, -margin)) if margin else ((0, 0),):
            i, j = math.floor((x + dx - ox) / CELL), math.floor((y + dy - oy) / CELL)
            if not (0 <= i < gx and 0 <= j < gy and self.free[j, i]):
                return False
        return True


def make_world(rng: np.random.Generator, st: Style, route_len: float = 120.0) -> World:
    """One map: the corridor legs carved into an occupancy grid, side openings, obstacles on the way (and the
    expert's offset around them), then the map's materials and lighting. The steps draw from ``rng`` in
    this order, so a map is fixed by the generator's state."""
    legs = plan_legs(rng, st, route_len)
    free, origin = carve_legs(legs)
    path, path_width, leg_first = centre_line(legs)
    carve_openings(rng, legs, free, origin)
    walls = wall_segments(free, origin)  # from the grid before obstacles are carved into it (collisions only)
    obstacles, offset = place_obstacles(rng, st, legs, free, origin, leg_first, len(path))
    segments = _segments(rng, st, walls, obstacles)
    return World(style=st, **segments, **_materials_and_light(rng, st), free=free, origin=origin, path=path,
                 path_offset=offset, path_width=path_width)


def _segments(rng: np.random.Generator, st: Style, walls: tuple[np.ndarray, ...],
              obstacles: tuple[list[np.ndarray], ...]) -> dict[str, np.ndarray]:
    """Walls and obstacles as one list of vertical segments, with heights, families and texture offsets."""
    wp0, wp1, wn = walls
    p0s, p1s, nrm, hgt, fam = obstacles

    def cat(parts: list[np.ndarray], empty: tuple[int, ...]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(empty)

    obst = cat(p0s, (0, 2))
    tdir = (wp1 - wp0) / np.linalg.norm(wp1 - wp0, axis=1, keepdims=True)
    family = np.concatenate([np.full(len(wp0), FAMILY_WALL), cat(fam, (0,))])
    return {"p0": np.concatenate([wp0, obst]), "p1": np.concatenate([wp1, cat(p1s, (0, 2))]),
            "normal": np.concatenate([wn, cat(nrm, (0, 2))]),
            "height": np.concatenate([np.full(len(wp0), st.ceiling_h), cat(hgt, (0,))]),
            "family": family.astype(np.int64),
            "u0": np.concatenate([(wp0 * tdir).sum(1), rng.uniform(0, 3, len(obst))])}


def _materials_and_light(rng: np.random.Generator, st: Style) -> dict[str, object]:
    """The map's materials (the wing's paint, door / poster variants, boxes, a pillar, floor, ceiling) and its
    lighting: pools under each panel, some panels dim or off, a per-map level, ambient share and tint."""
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
    onoff = np.where(rng.uniform(size=(16, 16)) < rng.uniform(0.0, 0.25), rng.uniform(0.2, 0.6), 1.0)
    ambient, gain = rng.uniform(0.3, 0.55), rng.uniform(0.7, 1.25)
    pools = np.tile(_light_texture(st, cper, lcentre, _LIT_N), (16, 16))
    lit = gain * (ambient + (1 - ambient) * pools * np.repeat(np.repeat(onoff, _LIT_N, 0), _LIT_N, 1))
    return {"tex_rgb": tex_rgb.astype(np.float32), "tex_refl": tex_refl.astype(np.float32), "family_mat": family_mat,
            "floor_base": floor_base, "floor_hw": frgb.shape[0], "floor_period": fper,
            "ceil_base": floor_base + frgb.shape[0] * frgb.shape[1], "ceil_hw": crgb.shape[0], "ceil_period": cper,
            "lit": lit.astype(np.float32), "lit_scale": _LIT_N / cper,
            "tint": (1.0 + rng.uniform(-0.06, 0.06, 3)).astype(np.float32) * st.light}
