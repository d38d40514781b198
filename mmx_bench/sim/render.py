"""Sensors at the paper's geometry: three pinhole cameras and a VLP-16-like LiDAR.

Both sensors are rendered the same way, one frame at a time, fully vectorised:
2-D rays are cast per image column (cameras) or scan column (LiDAR) against the
world's segments, then each pixel or ring picks the first surface along its 3-D
ray: a box face (if the ray is low enough to hit it), else a wall or pillar, else
the floor or the ceiling. Walls are vertical planes and the cameras have no
pitch, so this column-then-row scheme is exactly perspective-correct.

Speed (measured: about 3.5-5 ms a frame for both sensors, 2.3-3 ms of it the cameras, on one core
of a shared 2-core AMD EPYC machine with other work running): per-column work (ray casts, materials,
wall lighting) is cheap; per-pixel work is a handful of float32 array ops, writes
in place, and one texture gather per sensor. Selections are ``np.copyto(where=)``
(coherent masks, no temporaries) rather than chains of ``np.where``.

Geometry follows docs/design.md section 1 (constants from :mod:`mmx_bench.sensors`):
cameras left/center/right yawed +60/0/-60 deg, 60 deg FOV, 120 x 192; LiDAR rows
+15 deg (row 0) to -15 deg, 450 columns from azimuth +90 deg (column 0, left) to
-90 deg, 0 = no return.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from mmx_bench import sensors
from mmx_bench.sim.layout import rotate
from mmx_bench.sim.rays import cast, visible_segments
from mmx_bench.sim.textures import FAMILY_WALL, N_VARIANTS, TEX_H, TEX_W, WALL_PERIOD
from mmx_bench.sim.world import World

CAM_HEIGHT = 0.30  # m above the floor, on the 1/6-scale truck's rack
LIDAR_HEIGHT = 0.45  # the VLP-16 sits on top
MAX_RANGE_M = 30.0  # beyond this the simulated LiDAR reports no return
FOCAL = (sensors.CAM_W / 2) / np.tan(np.radians(sensors.CAM_FOV_DEG / 2))  # px
F32 = np.float32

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

geometry = sensors.geometry(MAX_RANGE_M, cam_yaw_deg=list(sensors.CAM_YAW_DEG), cam_fov_deg=sensors.CAM_FOV_DEG,
                            cam_height_m=CAM_HEIGHT, lidar_height_m=LIDAR_HEIGHT)


_RIG_DIRS = np.concatenate([CAM_DIRS.reshape(-1, 2), LIDAR_DIRS])  # every column's ray: cameras, then LiDAR


def distance_falloff(dist: np.ndarray) -> np.ndarray:
    """Far surfaces are darker: corridor lighting does not reach into the distance."""
    return 1.0 / (1.0 + (np.minimum(dist, 60.0) / 14.0) ** 2)


def lighting(w: World, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Illuminance at points (relative to the map origin): light pools under the ceiling
    panels times the map's on/dim pattern."""
    n = w.lit.shape[0]
    iy, ix = (y * w.lit_scale).astype(np.int32) & (n - 1), (x * w.lit_scale).astype(np.int32) & (n - 1)
    return np.take(w.lit, iy * n + ix)


def _columns(w: World, t: np.ndarray, seg: np.ndarray, u: np.ndarray, o: np.ndarray, dirs: np.ndarray,
             lit: bool) -> dict[str, np.ndarray]:
    """Per-column attributes of a hit: texel base, top height, facing and (cameras) light."""
    s = np.maximum(seg, 0)
    fam = w.family[s]
    period = np.where(fam == FAMILY_WALL, WALL_PERIOD, 1.0)
    tile = np.floor(u / period).astype(np.int64)
    mat = w.family_mat[fam, (tile * 7919 + s * 104729) % N_VARIANTS]
    col = np.minimum(np.maximum(((u / period) % 1.0 * TEX_W).astype(np.int64), 0), TEX_W - 1)  # np.clip is slow
    norm = np.hypot(dirs[:, 0], dirs[:, 1])
    tt = np.where(np.isfinite(t), t, 0.0)
    nrm = w.normal[s]
    out = {"t": t, "tt": tt, "base": (mat * (TEX_H * TEX_W) + col).astype(np.int32), "top": w.height[s],
           "facing": np.abs(nrm[:, 0] * dirs[:, 0] + nrm[:, 1] * dirs[:, 1]) / norm}  # |cos| of the incidence
    if lit:
        light = lighting(w, o[0] - w.origin[0] + tt * dirs[:, 0], o[1] - w.origin[1] + tt * dirs[:, 1])
        out["light"] = light * distance_falloff(tt * norm)
    return out


def _wall_index(c: dict[str, np.ndarray], rise: np.ndarray, z0: float) -> np.ndarray:
    """[R, C] texel of a wall hit: its row is linear in the row's rise, TEX_H (1 - (z0 + t rise) / top)."""
    row = rise[:, None] * (-TEX_H * c["tt"] / c["top"]).astype(F32)
    row += (TEX_H * (1.0 - z0 / c["top"])).astype(F32)
    np.minimum(row, TEX_H - 1, out=row)  # a hit's row is >= -rounding: the cast truncates that to 0
    idx = row.astype(np.int32)
    idx *= TEX_W
    idx += c["base"]
    return idx


def _grid_index(t_s: np.ndarray, d: np.ndarray, off: np.ndarray, n: np.ndarray) -> np.ndarray:
    """[R, C] integer coordinate ``(off + t d)`` of a periodic texture of ``n`` (a power of two)
    texels per period; ``t_s`` and ``off`` are already in texels per metre."""
    x = t_s[:, None] * d
    x += off[:, None]
    i = x.astype(np.int32)
    i &= (n - 1)[:, None]  # & is a cheap modulo
    return i


@dataclass
class Surfaces:
    """The first surface along every (row, column) ray of one sensor."""

    t: np.ndarray  # [R, C] float32 ray parameter of the hit
    idx: np.ndarray  # [R, C] int32 flat texel index
    tall: np.ndarray  # [R, C] bool: a wall or pillar (else floor or ceiling, or a box if ``low``)
    low: np.ndarray | None  # [R, C] bool: a box face (None: no box in view)
    cols: dict  # per-column attributes of the tall and (if any) low hits
    fc_light: np.ndarray | None  # [R, C] illuminance times falloff of the floor/ceiling hits (cameras)

    def pick(self, tall: np.ndarray, low: np.ndarray | None, fc: np.ndarray) -> np.ndarray:
        """Per-pixel values from the tall hit's, the box's and the floor/ceiling's (broadcastable)."""
        out = np.array(np.broadcast_to(fc, self.t.shape), dtype=np.result_type(fc, tall))
        np.copyto(out, tall, where=self.tall)
        if self.low is not None:
            np.copyto(out, low, where=self.low)
        return out


def surfaces(w: World, o: np.ndarray, dirs: np.ndarray, rise: np.ndarray, z0: float, segs: np.ndarray,
             fc_falloff: np.ndarray | None = None, hits: dict | None = None) -> Surfaces:
    """Rays from ``o`` at height ``z0``: ``dirs [C, 2]`` per column, ``rise [R]`` (height gained
    per unit ray parameter) per row; ``fc_falloff [R, C]`` is the distance falloff of the
    floor/ceiling hits, fixed per sensor and map (given: light the surfaces, for cameras);
    ``hits`` is :func:`cast`'s result for ``dirs`` if the caller has it already."""
    h, rise = w.style.ceiling_h, rise.astype(F32)
    c = cast(w, o, dirs, segs) if hits is None else hits
    ceil = rise > 0
    t_fc = np.where(ceil, (h - z0) / np.maximum(rise, 1e-9), z0 / -np.minimum(rise, -1e-9)).astype(F32)
    lit = fc_falloff is not None
    tall = _columns(w, c["t_tall"], c["seg_tall"], c["u_tall"], o, dirs, lit)
    cols = {"tall": tall}
    m_tall = tall["t"][None] < t_fc[:, None]
    m_low = None
    t = np.repeat(t_fc[:, None], len(dirs), axis=1)
    np.copyto(t, tall["t"].astype(F32)[None], where=m_tall)
    # floor and ceiling: periodic textures in world coordinates relative to the map origin
    d32, ox, oy = dirs.astype(F32), o[0] - w.origin[0], o[1] - w.origin[1]
    hw = np.where(ceil, w.ceil_hw, w.floor_hw).astype(np.int32)
    scale = np.where(ceil, w.ceil_hw / w.ceil_period, w.floor_hw / w.floor_period)
    ts = (t_fc * scale).astype(F32)
    idx = _grid_index(ts, d32[:, 1], (oy * scale).astype(F32), hw)
    idx *= hw[:, None]
    idx += _grid_index(ts, d32[:, 0], (ox * scale).astype(F32), hw)
    idx += np.where(ceil, w.ceil_base, w.floor_base).astype(np.int32)[:, None]
    fc_light = None
    if lit:
        n = np.full(len(rise), w.lit.shape[0], dtype=np.int32)
        tl = (t_fc * w.lit_scale).astype(F32)
        li = _grid_index(tl, d32[:, 1], np.full(len(rise), oy * w.lit_scale, dtype=F32), n)
        li *= n[:, None]
        li += _grid_index(tl, d32[:, 0], np.full(len(rise), ox * w.lit_scale, dtype=F32), n)
        fc_light = np.take(w.lit, li)
        fc_light *= fc_falloff
    np.copyto(idx, _wall_index(tall, rise, z0), where=m_tall)
    front = c["t_low"] < tall["t"]
    if front.any():  # a box in view: rays low enough hit its face first (boxes are taller than sensors)
        cols["low"] = low = _columns(w, c["t_low"], c["seg_low"], c["u_low"], o, dirs, lit)
        thr = np.where(front, (low["top"] - z0) / np.where(front, low["tt"], 1.0), -np.inf).astype(F32)
        m_low = (rise[:, None] <= thr[None]) & (low["t"][None] < t_fc[:, None])
        np.copyto(t, low["t"].astype(F32)[None], where=m_low)
        np.copyto(idx, _wall_index(low, rise, z0), where=m_low)
    return Surfaces(t=t, idx=idx, tall=m_tall, low=m_low, cols=cols, fc_light=fc_light)


def _fc_falloff(w: World, dirs: np.ndarray, rise: np.ndarray, z0: float) -> np.ndarray:
    h = w.style.ceiling_h
    t_fc = np.where(rise < 0, z0 / -np.minimum(rise, -1e-9), (h - z0) / np.maximum(rise, 1e-9))
    return distance_falloff(t_fc[:, None] * np.linalg.norm(dirs, axis=1)[None]).astype(F32)


def _shade(c: dict | None) -> np.ndarray | None:
    """A camera's per-column brightness of a wall hit: grazing walls look darker."""
    return None if c is None else (c["light"] * (0.65 + 0.35 * c["facing"])).astype(F32)


class Renderer:
    """Renders one map's frames; holds what is fixed per map (noise bank, falloffs)."""

    def __init__(self, w: World, rng: np.random.Generator, n_noise: int = 12, noise_std: float = 3.0,
                 blur_px: float = 0.0) -> None:
        """``noise_std``: the cameras' sensor noise (grey levels); ``blur_px``: their defocus (Gaussian
        sigma, pixels; 0 = sharp). Both are the simulator's camera-quality settings (``SimConfig``)."""
        self.w, self.n_noise, self.noise_std, self.blur_px = w, n_noise, noise_std, blur_px
        self.reseed(rng)
        yy, xx = np.meshgrid(np.linspace(-1, 1, sensors.CAM_H), np.linspace(-1, 1, sensors.CAM_W), indexing="ij")
        self.vignette = np.tile(1.0 - 0.18 * (xx**2 + 0.6 * yy**2), 3).astype(F32)  # [H, 3W]
        self.cam_falloff = _fc_falloff(w, CAM_DIRS.reshape(-1, 2), CAM_RISE, CAM_HEIGHT)
        self.tex = np.ascontiguousarray((w.tex_rgb * w.tint).T)  # [3, T] planar, tinted by the map's light

    def reseed(self, rng: np.random.Generator) -> None:
        """Start a new chunk of frames: its own noise stream and camera noise bank (the rest is per map)."""
        self.rng = rng
        self.noise = rng.standard_normal((self.n_noise, sensors.CAM_H, 3 * sensors.CAM_W), dtype=F32)
        self.noise *= self.noise_std

    def frame(self, pose: np.ndarray, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Both sensors at a rig pose (x, y, yaw): cameras, then LiDAR (see :meth:`cameras`, :meth:`lidar`).

        ``rng``: take this frame's draws (exposure jitter, sensor noise) from it instead of the
        renderer's own stream, so that several drives on one map keep apart (closed-loop episodes).
        """
        if rng is not None:
            own, self.rng = self.rng, rng
            try:
                return self.frame(pose)
            finally:
                self.rng = own
        o, yaw = pose[:2].astype(np.float64), float(pose[2])
        segs = visible_segments(self.w, o, yaw, MAX_RANGE_M)  # shared: both sensors sit on the same rig point
        dirs = rotate(_RIG_DIRS, yaw)
        hits = cast(self.w, o, dirs, segs)  # one cast for both: fewer, larger ops
        n = len(CAM_DIRS.reshape(-1, 2))
        return (self._cameras(o, dirs[:n], segs, {k: v[:n] for k, v in hits.items()}),
                self._lidar(o, dirs[n:], segs, {k: v[n:] for k, v in hits.items()}))

    def cameras(self, pose: np.ndarray) -> np.ndarray:
        """uint8 ``[3 cams, 3 RGB, H, W]`` for a rig pose (x, y, yaw)."""
        o, yaw = pose[:2].astype(np.float64), float(pose[2])
        return self._cameras(o, rotate(CAM_DIRS, yaw).reshape(-1, 2), visible_segments(self.w, o, yaw, MAX_RANGE_M))

    def lidar(self, pose: np.ndarray) -> np.ndarray:
        """float32 ``[2, 16, 450]``: range / MAX_RANGE_M and reflectivity / 255, 0 = no return."""
        o, yaw = pose[:2].astype(np.float64), float(pose[2])
        return self._lidar(o, rotate(LIDAR_DIRS, yaw), visible_segments(self.w, o, yaw, MAX_RANGE_M))

    def _cameras(self, o: np.ndarray, dirs: np.ndarray, segs: np.ndarray, hits: dict | None = None) -> np.ndarray:
        H, W = sensors.CAM_H, sensors.CAM_W  # dirs: the three cameras side by side, [3 W, 2]
        s = surfaces(self.w, o, dirs, CAM_RISE, CAM_HEIGHT, segs, self.cam_falloff, hits)
        shade = s.pick(_shade(s.cols["tall"]), _shade(s.cols.get("low")), s.fc_light)  # [H, 3W]
        # auto-exposure (a partial correction towards mid grey, metered on every 4th pixel) and jitter
        sub = np.take(self.tex, s.idx[::4, ::4], axis=1) * shade[::4, ::4]
        lum = sub.reshape(3, -1, 3, W // 4).mean(axis=(0, 1, 3))
        gain = np.clip((0.42 / np.maximum(lum, 1e-3)) ** 0.6, 0.5, 2.5) * self.rng.lognormal(0.0, 0.06, 3) * 255
        shade *= self.vignette
        shade *= np.repeat(gain, W).astype(F32)
        img = np.take(self.tex, s.idx, axis=1)  # [3 RGB, H, 3W]
        img *= shade
        if self.blur_px > 0:  # defocus within each camera's own image (the three sit side by side)
            img = gaussian_filter(img.reshape(3, H, 3, W), sigma=(0, self.blur_px, 0, self.blur_px),
                                  mode="nearest", truncate=3.0).reshape(3, H, 3 * W)
        img += self.noise[self.rng.integers(len(self.noise))]
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8).reshape(3, H, 3, W).transpose(2, 0, 1, 3)

    def _lidar(self, o: np.ndarray, dirs: np.ndarray, segs: np.ndarray, hits: dict | None = None) -> np.ndarray:
        w, rng = self.w, self.rng
        s = surfaces(w, o, dirs, np.tan(LIDAR_EL), LIDAR_HEIGHT, segs, None, hits)
        cos_el = np.cos(LIDAR_EL).astype(F32)[:, None]
        low = s.cols.get("low")
        cos_inc = s.pick(s.cols["tall"]["facing"].astype(F32) * cos_el,
                         None if low is None else low["facing"].astype(F32) * cos_el,
                         np.abs(np.sin(LIDAR_EL)).astype(F32)[:, None])
        noise = rng.standard_normal((2, *s.t.shape), dtype=F32)
        rng_m = s.t / cos_el + 0.015 * noise[0]
        refl = np.take(w.tex_refl, s.idx) * (0.25 + 0.75 * cos_inc) + 1.5 * noise[1]
        # no return: out of range, grazing incidence, too dark a surface, random dropouts
        lost = (rng_m > MAX_RANGE_M) | (cos_inc < 0.1) | (refl < 2.0) | (rng.random(s.t.shape, dtype=F32) < 0.003)
        out = np.stack([rng_m * (1 / MAX_RANGE_M), refl * (1 / 255.0)])
        np.clip(out, 0, 1, out=out)
        out[:, lost] = 0.0
        return out
