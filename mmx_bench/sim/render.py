"""Sensors at the paper's geometry: three pinhole cameras and a VLP-16-like LiDAR.

Both sensors are rendered the same way, one frame at a time, fully vectorised:
2-D rays are cast per image column (cameras) or scan column (LiDAR) against the
world's segments, then each pixel or ring picks the first surface along its 3-D
ray: a box face (if the ray is low enough to hit it), else a wall or pillar, else
the floor or the ceiling. Walls are vertical planes and the cameras have no
pitch, so this column-then-row scheme is exactly perspective-correct.

Geometry follows DESIGN.md section 1 (constants from :mod:`mmx_bench.sensors`):
cameras left/center/right yawed +60/0/-60 deg, 60 deg FOV, 120 x 192; LiDAR rows
+15 deg (row 0) to -15 deg, 450 columns from azimuth +90 deg (column 0, left) to
-90 deg, 0 = no return.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmx_bench import sensors
from mmx_bench.sim.world import N_VARIANTS, TEX_H, TEX_W, WALL_PERIOD, World

CAM_HEIGHT = 0.30  # m above the floor, on the 1/6-scale truck's rack
LIDAR_HEIGHT = 0.45  # the VLP-16 sits on top
MAX_RANGE_M = 30.0  # beyond this the simulated LiDAR reports no return
FOCAL = (sensors.CAM_W / 2) / np.tan(np.radians(sensors.CAM_FOV_DEG / 2))  # px

# per-column ray directions in the rig frame (x forward, y left), and per-row rises
_xu = (np.arange(sensors.CAM_W) + 0.5 - sensors.CAM_W / 2) / FOCAL  # rightward slope of each column
_cam_yaw = np.radians(np.array(sensors.CAM_YAW_DEG))
# [3, W, 2]: forward component 1 along each camera's axis, so ray parameter = depth
CAM_DIRS = np.stack([np.cos(_cam_yaw)[:, None] + _xu[None] * np.sin(_cam_yaw)[:, None],
                     np.sin(_cam_yaw)[:, None] - _xu[None] * np.cos(_cam_yaw)[:, None]], axis=-1)
CAM_RISE = -(np.arange(sensors.CAM_H) + 0.5 - sensors.CAM_H / 2) / FOCAL  # z gained per unit depth, row 0 up
LIDAR_AZ = np.radians(90.0 - sensors.LIDAR_COL_STEP_DEG * (np.arange(sensors.LIDAR_COLS) + 0.5))
LIDAR_DIRS = np.stack([np.cos(LIDAR_AZ), np.sin(LIDAR_AZ)], -1)  # unit: ray parameter = horizontal distance
LIDAR_EL = np.radians(sensors.LIDAR_RING_TOP_DEG - sensors.LIDAR_RING_STEP_DEG * np.arange(sensors.LIDAR_RINGS))

geometry = {
    "cam_names": list(sensors.CAM_NAMES),
    "cam_yaw_deg": list(sensors.CAM_YAW_DEG),
    "cam_fov_deg": sensors.CAM_FOV_DEG,
    "cam_hw": [sensors.CAM_H, sensors.CAM_W],
    "cam_height_m": CAM_HEIGHT,
    "lidar_rings": sensors.LIDAR_RINGS,
    "lidar_cols": sensors.LIDAR_COLS,
    "lidar_ring_top_deg": sensors.LIDAR_RING_TOP_DEG,
    "lidar_ring_step_deg": sensors.LIDAR_RING_STEP_DEG,
    "lidar_col_step_deg": sensors.LIDAR_COL_STEP_DEG,
    "lidar_height_m": LIDAR_HEIGHT,
    "max_range_m": MAX_RANGE_M,
}


def _rotate(dirs: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * dirs[..., 0] - s * dirs[..., 1], s * dirs[..., 0] + c * dirs[..., 1]], -1)


def visible_segments(w: World, o: np.ndarray, yaw: float, max_range: float = MAX_RANGE_M) -> np.ndarray:
    """Indices of segments that can be the first hit of a forward ray from ``o``:
    front-facing, within range, not entirely behind."""
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    q0, q1 = w.p0 - o, w.p1 - o
    facing = (w.normal * -q0).sum(1) > 1e-9
    ahead = (q0 @ fwd > -1e-6) | (q1 @ fwd > -1e-6)
    e = q1 - q0
    lam = np.clip(-(q0 * e).sum(1) / np.maximum((e * e).sum(1), 1e-12), 0, 1)
    near = np.hypot(*(q0 + lam[:, None] * e).T) < max_range
    return np.flatnonzero(facing & ahead & near)


def cast(w: World, o: np.ndarray, dirs: np.ndarray, segs: np.ndarray) -> dict[str, np.ndarray]:
    """First tall (wall, pillar) and first low (box) hit of 2-D rays ``dirs [R, 2]``.

    Returns ray parameters ``t_tall``, ``t_low`` (inf if none), the segment hit
    (-1 if none), the low hit's top height and the texture coordinate along the segment.
    """
    p0, e = w.p0[segs] - o, w.p1[segs] - w.p0[segs]
    dx, dy = dirs[:, 0:1], dirs[:, 1:2]
    den = dx * e[:, 1] - dy * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (p0[:, 0] * e[:, 1] - p0[:, 1] * e[:, 0]) / den
        lam = (p0[:, 0] * dy - p0[:, 1] * dx) / den
    hit = (t > 1e-6) & (lam >= 0) & (lam <= 1)
    tall = w.height[segs] >= w.style.ceiling_h - 1e-6
    out = {}
    for name, sel in (("tall", tall), ("low", ~tall)):
        tt = np.where(hit & sel[None], t, np.inf)
        k = tt.argmin(1) if len(segs) else np.zeros(len(dirs), dtype=np.int64)
        tk = tt[np.arange(len(dirs)), k] if len(segs) else np.full(len(dirs), np.inf)
        ok = np.isfinite(tk)
        seg = np.where(ok, segs[k] if len(segs) else -1, -1)
        lk = lam[np.arange(len(dirs)), k] if len(segs) else np.zeros(len(dirs))
        out[f"t_{name}"] = tk
        out[f"seg_{name}"] = seg
        out[f"u_{name}"] = np.where(ok, lk * np.hypot(e[k, 0], e[k, 1]) + w.u0[seg], 0.0) if len(segs) else lk
    out["h_low"] = np.where(out["seg_low"] >= 0, w.height[out["seg_low"]], 0.0)
    return out


def _seg_columns(w: World, c: dict[str, np.ndarray], which: str, o: np.ndarray, dirs: np.ndarray) -> dict:
    """Per-column attributes of the tall or low hit: texel base, top height, facing, light."""
    seg, u, t = c[f"seg_{which}"], c[f"u_{which}"], c[f"t_{which}"]
    s = np.maximum(seg, 0)
    period = np.where(w.family[s] == 0, WALL_PERIOD, 1.0)
    tile = np.floor(u / period).astype(np.int64)
    mat = w.family_mat[w.family[s], (tile * 7919 + s * 104729) % N_VARIANTS]
    col = np.clip(((u / period) % 1.0 * TEX_W).astype(np.int64), 0, TEX_W - 1)
    norm = np.linalg.norm(dirs, axis=1)
    facing = np.abs((w.normal[s] * dirs).sum(1)) / norm  # |cos| of the angle of incidence in the plane
    tt = np.where(np.isfinite(t), t, 0.0)
    light = lighting(w, o[0] - w.origin[0] + tt * dirs[:, 0], o[1] - w.origin[1] + tt * dirs[:, 1])
    f32 = np.float32
    return {"base": (mat * (TEX_H * TEX_W) + col).astype(np.int32), "top": w.height[s].astype(f32),
            "facing": facing.astype(f32), "light": (light * distance_falloff(tt * norm)).astype(f32),
            "t": t.astype(f32)}


def distance_falloff(dist: np.ndarray) -> np.ndarray:
    """Far surfaces are darker: corridor lighting does not reach into the distance."""
    return 1.0 / (1.0 + (np.minimum(dist, 60.0) / 14.0) ** 2)


def lighting(w: World, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Illuminance at points (relative to the map origin): light pools under the ceiling
    panels times the map's on/dim pattern."""
    n = w.lit.shape[0]
    iy, ix = (y * w.lit_scale).astype(np.int32) & (n - 1), (x * w.lit_scale).astype(np.int32) & (n - 1)
    return np.take(w.lit, iy * n + ix)


@dataclass
class Surfaces:
    """The first surface along every (row, column) ray of one sensor."""

    t: np.ndarray  # [R, C] ray parameter of the hit
    idx: np.ndarray  # [R, C] int32 flat texel index
    seg_hit: np.ndarray  # [R, C] bool: wall, pillar or box (else floor or ceiling)
    facing: np.ndarray  # [R, C] |cos| of the in-plane incidence angle (walls; 1 on floor/ceiling)
    light: np.ndarray  # [R, C] illuminance times distance falloff


def surfaces(w: World, o: np.ndarray, dirs: np.ndarray, rise: np.ndarray, z0: float, segs: np.ndarray,
             fc_falloff: np.ndarray) -> Surfaces:
    """Rays from ``o`` at height ``z0``: ``dirs [C, 2]`` per column, ``rise [R]`` (height gained
    per unit ray parameter) per row; ``fc_falloff [R, C]`` is the distance falloff of the
    floor/ceiling hits, fixed per sensor and map."""
    h, rise = w.style.ceiling_h, rise.astype(np.float32)
    c = cast(w, o, dirs, segs)
    t_fc = np.where(rise < 0, z0 / -np.minimum(rise, -1e-9), (h - z0) / np.maximum(rise, 1e-9)).astype(np.float32)
    tall = _seg_columns(w, c, "tall", o, dirs)
    wall = tall["t"][None] < t_fc[:, None]
    # texel row of a wall hit is linear in the row's rise: TEX_H (1 - (z0 + t rise) / top)
    tt = np.where(np.isfinite(tall["t"]), tall["t"], 0.0)
    a, b = TEX_H * (1.0 - z0 / tall["top"]), TEX_H * tt / tall["top"]
    base, light, facing, t_seg = tall["base"], tall["light"], tall["facing"], tall["t"]
    if (c["seg_low"] >= 0).any():  # a box in view: rays low enough hit its face first
        low = _seg_columns(w, c, "low", o, dirs)
        tl = np.where(np.isfinite(low["t"]), low["t"], 0.0)
        box = (low["t"] < tall["t"])[None] & (z0 + tl[None] * rise[:, None] <= low["top"][None]) & (
            low["t"][None] < t_fc[:, None])
        sel = lambda x, y: np.where(box, x[None], y[None])  # noqa: E731
        a, b = sel(TEX_H * (1.0 - z0 / low["top"]), a), sel(TEX_H * tl / low["top"], b)
        base, light, facing, t_seg = sel(low["base"], base), sel(low["light"], light), sel(
            low["facing"], facing), sel(low["t"], t_seg)
        wall = wall | box
    row = np.clip(a - b * rise[:, None], 0, TEX_H - 1).astype(np.int32)
    idx_seg = base + row * TEX_W

    # floor and ceiling: periodic textures in world coordinates relative to the map origin
    floor = rise < 0
    d32 = dirs.astype(np.float32)
    x = np.float32(o[0] - w.origin[0]) + t_fc[:, None] * d32[None, :, 0]
    y = np.float32(o[1] - w.origin[1]) + t_fc[:, None] * d32[None, :, 1]
    scale = np.where(floor, w.floor_hw / w.floor_period, w.ceil_hw / w.ceil_period).astype(np.float32)[:, None]
    hw = np.where(floor, w.floor_hw, w.ceil_hw).astype(np.int32)[:, None]
    fb = np.where(floor, w.floor_base, w.ceil_base).astype(np.int32)[:, None]
    tx = (x * scale).astype(np.int32) & (hw - 1)  # texture sizes are powers of two: & is a cheap modulo
    ty = (y * scale).astype(np.int32) & (hw - 1)
    idx_fc = fb + ty * hw + tx
    lit_fc = lighting(w, x, y)
    return Surfaces(
        t=np.where(wall, t_seg, t_fc[:, None]),
        idx=np.where(wall, idx_seg, idx_fc),
        seg_hit=wall,
        facing=np.where(wall, facing, np.float32(1.0)),
        light=np.where(wall, light, lit_fc * fc_falloff),
    )


@dataclass
class CameraNoise:
    """Per-map noise bank (drawing fresh Gaussian noise per pixel costs more than rendering)."""

    bank: np.ndarray  # [K, 3, H, W] int8
    vignette: np.ndarray  # [H, W] float32

    @classmethod
    def make(cls, rng: np.random.Generator, k: int = 12) -> CameraNoise:
        bank = np.clip(rng.normal(0.0, 3.0, (k, 3, sensors.CAM_H, sensors.CAM_W)), -127, 127).astype(np.int8)
        yy, xx = np.meshgrid(np.linspace(-1, 1, sensors.CAM_H), np.linspace(-1, 1, sensors.CAM_W), indexing="ij")
        vignette = (1.0 - 0.18 * (xx**2 + 0.6 * yy**2)).astype(np.float32)
        return cls(bank, vignette)


def _fc_falloff(w: World, dirs: np.ndarray, rise: np.ndarray, z0: float) -> np.ndarray:
    h = w.style.ceiling_h
    t_fc = np.where(rise < 0, z0 / -np.minimum(rise, -1e-9), (h - z0) / np.maximum(rise, 1e-9))
    return distance_falloff(t_fc[:, None] * np.linalg.norm(dirs, axis=1)[None]).astype(np.float32)


class Renderer:
    """Renders one map's frames; holds what is fixed per map (noise bank, falloffs)."""

    def __init__(self, w: World, rng: np.random.Generator, n_noise: int = 12) -> None:
        self.w, self.rng = w, rng
        self.noise = rng.normal(0.0, 3.0, (n_noise, sensors.CAM_H, 3 * sensors.CAM_W)).astype(np.float32)
        yy, xx = np.meshgrid(np.linspace(-1, 1, sensors.CAM_H), np.linspace(-1, 1, sensors.CAM_W), indexing="ij")
        self.vignette = np.tile(1.0 - 0.18 * (xx**2 + 0.6 * yy**2), 3).astype(np.float32)  # [H, 3W]
        self.cam_falloff = _fc_falloff(w, CAM_DIRS.reshape(-1, 2), CAM_RISE, CAM_HEIGHT)
        self.lidar_falloff = np.ones((sensors.LIDAR_RINGS, sensors.LIDAR_COLS), dtype=np.float32)
        self.tex = np.ascontiguousarray((w.tex_rgb * w.tint).T)  # [3, T] planar, tinted by the map's light

    def cameras(self, pose: np.ndarray) -> np.ndarray:
        """uint8 ``[3 cams, 3 RGB, H, W]`` for a rig pose (x, y, yaw)."""
        w, o, yaw = self.w, pose[:2].astype(np.float64), float(pose[2])
        dirs = _rotate(CAM_DIRS, yaw).reshape(-1, 2)  # the three cameras side by side: [3 W, 2]
        s = surfaces(w, o, dirs, CAM_RISE, CAM_HEIGHT, visible_segments(w, o, yaw), self.cam_falloff)
        shade = (s.light * (0.65 + 0.35 * s.facing)).astype(np.float32)  # grazing walls look darker
        img = np.take(self.tex, s.idx, axis=1) * shade  # [3 RGB, H, 3W]
        # auto-exposure (a partial correction towards mid grey) and per-camera jitter
        lum = img[:, ::4, ::4].reshape(3, -1, 3, sensors.CAM_W // 4).mean(axis=(0, 1, 3))
        gain = np.clip((0.42 / np.maximum(lum, 1e-3)) ** 0.6, 0.5, 2.5) * self.rng.lognormal(0.0, 0.06, 3) * 255
        img *= self.vignette * np.repeat(gain, sensors.CAM_W).astype(np.float32)
        img += self.noise[self.rng.integers(len(self.noise))]
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8).reshape(3, sensors.CAM_H, 3, sensors.CAM_W).transpose(2, 0, 1, 3)

    def lidar(self, pose: np.ndarray) -> np.ndarray:
        """float32 ``[2, 16, 450]``: range / MAX_RANGE_M and reflectivity / 255, 0 = no return."""
        w, o, yaw, rng = self.w, pose[:2].astype(np.float64), float(pose[2]), self.rng
        dirs = _rotate(LIDAR_DIRS, yaw)
        s = surfaces(w, o, dirs, np.tan(LIDAR_EL), LIDAR_HEIGHT, visible_segments(w, o, yaw), self.lidar_falloff)
        cos_el = np.cos(LIDAR_EL)[:, None]
        rng_m = s.t / cos_el + rng.normal(0.0, 0.015, s.t.shape)
        cos_inc = np.where(s.seg_hit, s.facing * cos_el, np.abs(np.sin(LIDAR_EL))[:, None])
        refl = np.take(w.tex_refl, s.idx) * (0.25 + 0.75 * cos_inc) + rng.normal(0.0, 1.5, s.t.shape)
        # no return: out of range, grazing incidence, too dark a surface, random dropouts
        lost = (rng_m > MAX_RANGE_M) | (cos_inc < 0.1) | (refl < 2.0) | (rng.uniform(size=s.t.shape) < 0.003)
        out = np.stack([np.clip(rng_m / MAX_RANGE_M, 0, 1), np.clip(refl / 255.0, 0, 1)]).astype(np.float32)
        out[:, lost] = 0.0
        return out
