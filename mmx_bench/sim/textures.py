"""A building's style and its materials: what the walls, boxes, pillars, floor and ceiling look like to
the cameras (RGB) and to the LiDAR (reflectivity), and how the ceiling lights fall (``sim/world.py``
lays out the floor plans in a style)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmx_bench.config import SimConfig

TEX_H, TEX_W = 128, 192  # every surface texture, rows top (v = 1) to bottom (v = 0)
WALL_PERIOD = 3.0  # a wall texture tile spans 3 m: one door or poster at most
FAMILY_WALL, FAMILY_BOX, FAMILY_PILLAR = 0, 1, 2
N_VARIANTS = 64  # per-family table of material ids, indexed by a hash of the tile
_LIT_N = 32  # illuminance texels per ceiling period


# --- building style ------------------------------------------------------------------
@dataclass(frozen=True)
class Style:
    ceiling_h: float
    width_lo: float
    width_hi: float
    leg_lo: float  # corridor legs between turns (m)
    leg_hi: float
    obstacle_min_leg_m: float  # obstacles: on legs longer than this, this far from their ends, one per every_m
    obstacle_margin_m: float
    obstacle_every_m: float
    wall_paints: np.ndarray  # [3, 3] RGB in [0, 1], one per wing
    baseboard: np.ndarray  # [3]
    door: np.ndarray  # [3]
    door_frame: np.ndarray  # [3]
    rail: bool  # a chair rail stripe on the walls
    floor_a: np.ndarray  # [3] tile colours
    floor_b: np.ndarray
    grout: np.ndarray
    tile_m: float
    checker: bool
    ceiling: np.ndarray
    light: np.ndarray  # light colour (colour temperature)
    light_tiles: int  # a light panel every n x n ceiling tiles
    poster_rate: float
    door_rate: float
    wall_floor_contrast: float  # SimConfig.wall_floor_contrast (1: the materials' own colours)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return (v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)).astype(np.float32)


def make_style(rng: np.random.Generator, sim: SimConfig | None = None) -> Style:
    """A building style; ``sim`` sets its corridor widths and leg lengths (default: the calibrated ones)."""
    sim = sim or SimConfig()
    hue = rng.uniform()
    paints = np.stack([_hsv((hue + rng.uniform(-0.15, 0.15)) % 1, rng.uniform(0.05, 0.3), rng.uniform(0.72, 0.95))
                       for _ in range(3)])
    floor_hue = rng.uniform()
    fa = _hsv(floor_hue, rng.uniform(0.05, 0.35), rng.uniform(0.35, 0.7))
    fb = _hsv((floor_hue + rng.uniform(-0.1, 0.1)) % 1, rng.uniform(0.0, 0.3), rng.uniform(0.2, 0.8))
    warm = rng.uniform()
    return Style(
        ceiling_h=float(rng.uniform(2.6, 3.2)),
        width_lo=sim.width_lo,
        width_hi=sim.width_hi,
        leg_lo=sim.leg_lo,
        leg_hi=sim.leg_hi,
        obstacle_min_leg_m=sim.obstacle_min_leg_m,
        obstacle_margin_m=sim.obstacle_margin_m,
        obstacle_every_m=sim.obstacle_every_m,
        wall_paints=paints,
        baseboard=_hsv(rng.uniform(), rng.uniform(0, 0.4), rng.uniform(0.05, 0.3)),
        door=_hsv(rng.uniform(0.05, 0.12) if rng.uniform() < 0.6 else rng.uniform(), rng.uniform(0.3, 0.7),
                  rng.uniform(0.25, 0.6)),
        door_frame=_hsv(rng.uniform(), rng.uniform(0, 0.2), rng.uniform(0.3, 0.9)),
        rail=bool(rng.uniform() < 0.5),
        floor_a=fa,
        floor_b=fb,
        grout=fa * 0.5,
        tile_m=float(rng.choice([0.3, 0.4, 0.5, 0.6])),
        checker=bool(rng.uniform() < 0.4),
        ceiling=_hsv(rng.uniform(), 0.03, rng.uniform(0.8, 0.95)),
        light=np.array([1.0, 0.93 + 0.07 * warm, 0.8 + 0.2 * (1 - warm)], dtype=np.float32),
        light_tiles=int(rng.integers(3, 6)),
        poster_rate=float(rng.uniform(0.15, 0.35)),
        door_rate=float(rng.uniform(0.15, 0.35)),
        wall_floor_contrast=sim.wall_floor_contrast,
    )


# --- textures --------------------------------------------------------------------------
# Each material is an RGB texture [TEX_H, TEX_W, 3] in [0, 1+] and a LiDAR
# reflectivity texture [TEX_H, TEX_W] in 0..255 (VLP-16 calibrated scale: 0-100
# diffuse, above 100 retro-reflective).
def _noise(rng: np.random.Generator, amp: float, shape: tuple[int, int] = (TEX_H, TEX_W)) -> np.ndarray:
    return (1.0 + amp * rng.standard_normal(shape)).astype(np.float32)[..., None]


def _lum(rgb: np.ndarray) -> np.ndarray:
    # not ``rgb @ weights``: BLAS kernels round per CPU, and the bytes must not (layout.rotate)
    return rgb[..., 0] * np.float32(0.3) + rgb[..., 1] * np.float32(0.59) + rgb[..., 2] * np.float32(0.11)


def _towards(rgb: np.ndarray, paint: np.ndarray, contrast: float) -> np.ndarray:
    """``rgb`` with its difference from the wall ``paint`` scaled by ``contrast`` (1: unchanged, the same bytes)."""
    return rgb if contrast == 1.0 else paint + np.float32(contrast) * (rgb - paint)


def _wall_texture(rng: np.random.Generator, st: Style, paint: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    h, w = TEX_H, TEX_W
    rgb = np.broadcast_to(paint, (h, w, 3)) * _noise(rng, 0.03)
    refl = 20.0 + 70.0 * _lum(rgb)
    row = lambda z: int(np.clip(round((1.0 - z / st.ceiling_h) * h), 0, h))  # noqa: E731  row of height z
    col = lambda u: int(np.clip(round(u / WALL_PERIOD * w), 0, w))  # noqa: E731
    if st.rail:
        rgb[row(0.95) : row(0.88)] = paint * 0.75
    if kind == "door":
        u0 = rng.uniform(0.4, WALL_PERIOD - 1.4)
        c0, c1, top = col(u0), col(u0 + 0.9), row(2.1)
        rgb[top - 2 :, c0 - 2 : c1 + 2] = st.door_frame
        rgb[top:, c0:c1] = st.door * _noise(rng, 0.06, (h - top, c1 - c0))
        refl[top - 2 :, c0 - 2 : c1 + 2] = 35.0
        refl[top:, c0:c1] = 15.0 + 50.0 * _lum(st.door)
        hr, hc = row(1.0), c1 - 6 if rng.uniform() < 0.5 else c0 + 4
        rgb[hr - 2 : hr + 2, hc : hc + 3] = 0.9
        refl[hr - 2 : hr + 2, hc : hc + 3] = 160.0  # metal handle: a strong return
        if rng.uniform() < 0.4:  # a glass window in the door
            rgb[row(1.9) : row(1.3), c0 + 6 : c1 - 6] = np.array([0.25, 0.3, 0.35])
    elif kind in ("poster", "board"):
        wdt, hgt = rng.uniform(0.5, 1.1), rng.uniform(0.5, 0.9)
        u0, z0 = rng.uniform(0.2, WALL_PERIOD - wdt - 0.2), rng.uniform(1.0, 1.4)
        r0, r1, c0, c1 = row(z0 + hgt), row(z0), col(u0), col(u0 + wdt)
        if kind == "poster":
            rgb[r0:r1, c0:c1] = 0.92
            for _ in range(3):  # colourful blocks on a white sheet
                a, b = sorted(rng.integers(r0 + 2, r1 - 2, 2)), sorted(rng.integers(c0 + 2, c1 - 2, 2))
                rgb[a[0] : a[1] + 3, b[0] : b[1] + 3] = _hsv(rng.uniform(), rng.uniform(0.5, 1), rng.uniform(0.4, 1))
        else:  # a cork notice board with papers
            rgb[r0:r1, c0:c1] = np.array([0.55, 0.38, 0.22]) * _noise(rng, 0.1, (r1 - r0, c1 - c0))
            for _ in range(6):
                a, b = rng.integers(r0, r1 - 8), rng.integers(c0, c1 - 6)
                rgb[a : a + 8, b : b + 6] = 0.95
        refl[r0:r1, c0:c1] = 15.0 + 80.0 * _lum(rgb[r0:r1, c0:c1])
    base = row(0.1)
    rgb[base:] = _towards(st.baseboard, paint, st.wall_floor_contrast)
    refl[base:] = 8.0  # dark rubber baseboard
    return np.ascontiguousarray(rgb, dtype=np.float32), refl.astype(np.float32)


def _box_texture(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    if rng.uniform() < 0.6:  # cardboard with a tape band
        base = _hsv(rng.uniform(0.06, 0.1), rng.uniform(0.4, 0.6), rng.uniform(0.45, 0.7))
        rgb = np.broadcast_to(base, (TEX_H, TEX_W, 3)) * _noise(rng, 0.06)
        rgb[:, TEX_W // 2 - 8 : TEX_W // 2 + 8] = base * 1.25
    else:  # a plastic crate
        base = _hsv(rng.uniform(), rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.8))
        rgb = np.broadcast_to(base, (TEX_H, TEX_W, 3)) * _noise(rng, 0.02)
        rgb[::16] *= 0.5
        rgb[:, ::24] *= 0.5
    refl = 10.0 + 60.0 * _lum(rgb)
    if rng.uniform() < 0.3:  # reflective safety tape
        rgb[20:28] = np.array([0.9, 0.9, 0.85])
        refl[20:28] = 200.0
    return np.ascontiguousarray(rgb, dtype=np.float32), refl.astype(np.float32)


def _pillar_texture(rng: np.random.Generator, st: Style) -> tuple[np.ndarray, np.ndarray]:
    base = np.full(3, rng.uniform(0.5, 0.75), dtype=np.float32) if rng.uniform() < 0.5 else st.wall_paints[0] * 0.9
    rgb = np.broadcast_to(base, (TEX_H, TEX_W, 3)) * _noise(rng, 0.08)
    refl = 15.0 + 60.0 * _lum(rgb)
    band = slice(int(TEX_H * (1 - 0.5 / st.ceiling_h)), int(TEX_H * (1 - 0.3 / st.ceiling_h)))
    stripes = ((np.arange(TEX_W) // 12) % 2).astype(bool)  # a yellow/black hazard band
    rgb[band] = np.where(stripes[:, None], np.array([0.9, 0.75, 0.1]), np.array([0.08, 0.08, 0.08]))
    refl[band] = np.where(stripes, 120.0, 10.0)
    return np.ascontiguousarray(rgb, dtype=np.float32), refl.astype(np.float32)


def _floor_texture(rng: np.random.Generator, st: Style) -> tuple[np.ndarray, np.ndarray, float]:
    """4 x 4 tiles, 32 px each; returns the texture and its period (m)."""
    n, px = 4, 32
    pick = (np.add.outer(np.arange(n), np.arange(n)) % 2).astype(bool) if st.checker else rng.uniform(size=(n, n)) < 0.3
    tiles = np.where(pick[..., None], st.floor_b, st.floor_a) * rng.uniform(0.9, 1.1, (n, n, 1))
    rgb = np.repeat(np.repeat(tiles, px, 0), px, 1) * _noise(rng, 0.05, (n * px, n * px))
    grout = (np.arange(n * px) % px) < 2
    rgb[grout] = st.grout
    rgb[:, grout] = st.grout
    refl = 5.0 + 45.0 * _lum(rgb)
    rgb = _towards(rgb, st.wall_paints.mean(0), st.wall_floor_contrast)  # after refl: the cameras' view only
    return np.ascontiguousarray(rgb, dtype=np.float32), refl.astype(np.float32), st.tile_m * n


def _ceiling_texture(rng: np.random.Generator, st: Style) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Acoustic tiles (0.6 m) with a light panel every ``light_tiles`` tiles; 128 px per period."""
    n, px = st.light_tiles, 128
    g = np.arange(px) / px * n  # position in tiles
    rgb = np.broadcast_to(st.ceiling, (px, px, 3)) * _noise(rng, 0.04, (px, px))
    grid = (g % 1.0) < 0.05
    rgb[grid] = st.ceiling * 0.6
    rgb[:, grid] = st.ceiling * 0.6
    panel_y, panel_x = (g > 0.1) & (g < 0.9), (g > 0.1) & (g < 1.9)  # a 0.6 x 1.2 m panel
    rgb[np.ix_(panel_y, panel_x)] = st.light * 2.5  # the panel glows; clipped after exposure
    refl = 10.0 + 60.0 * _lum(np.minimum(rgb, 1.0))
    centre = np.array([1.0, 0.5]) * 0.6  # light centre (x, y) in the period
    return np.ascontiguousarray(rgb, dtype=np.float32), refl.astype(np.float32), 0.6 * n, centre


def _light_texture(st: Style, period: float, centre: np.ndarray, n: int) -> np.ndarray:
    """Illuminance over one ceiling period from the 3 x 3 nearest panels (inverse square)."""
    g = (np.arange(n) + 0.5) / n * period
    x, y = np.meshgrid(g, g)  # [row = y, col = x]
    out = np.zeros((n, n))
    h2 = (0.75 * st.ceiling_h) ** 2  # a typical height difference between a panel and a lit surface
    for i in (-1, 0, 1):
        for j in (-1, 0, 1):
            d2 = (x - centre[0] - i * period) ** 2 + (y - centre[1] - j * period) ** 2
            out += h2 / (d2 + h2) ** 1.5 * np.sqrt(h2)
    return (out / out.max()).astype(np.float32)
