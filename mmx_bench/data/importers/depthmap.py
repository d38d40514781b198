"""A point cloud -> the paper's 16 x 450 front-180-degree depth map (docs/design.md section 1).

Conventions (the simulator's, so imported and simulated datasets mean the same):
x forward, y left, z up (ROS); azimuth = atan2(y, x), positive to the left.
Column j covers azimuth (90 - 0.4 (j+1), 90 - 0.4 j] deg, so column 0 is the leftmost
and points behind the sensor (outside (-90, 90]) are dropped. Row 0 is the +15 deg
ring, row 15 the -15 deg ring. Where several returns fall in one cell the nearest
wins. Channel 0 = range / max_range_m, channel 1 = reflectivity / 255, both clipped
to [0, 1]; a cell without a return is 0 in both.
"""

from __future__ import annotations

import numpy as np

from mmx_bench import sensors

ROWS, COLS = sensors.LIDAR_RINGS, sensors.LIDAR_COLS
TOP, STEP = sensors.LIDAR_RING_TOP_DEG, sensors.LIDAR_RING_STEP_DEG
COL_STEP = sensors.LIDAR_COL_STEP_DEG

# What a cloud's `ring` field means differs between drivers, so each order maps a
# ring value to its elevation (deg):
#   laser:     the VLP-16's firing order (laser id), as in its packets and its manual
#   bottom-up: sorted by elevation from the lowest ring (ROS velodyne_pointcloud, velodyne-decoder)
#   top-down:  sorted by elevation from the highest ring (row order)
VLP16_LASER_ELEV_DEG = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], dtype=np.float64)
RING_ELEV_DEG = {
    "laser": VLP16_LASER_ELEV_DEG,
    "bottom-up": -TOP + STEP * np.arange(ROWS, dtype=np.float64),
    "top-down": TOP - STEP * np.arange(ROWS, dtype=np.float64),
}
RING_ORDERS = ("auto", *RING_ELEV_DEG)


def elevation_deg(xyz: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))


def rows_from_elevation(xyz: np.ndarray) -> np.ndarray:
    """Row of the nearest ring; -1 for points more than half a ring step outside +-15 deg."""
    rows = np.rint((TOP - elevation_deg(xyz)) / STEP)
    return np.where((rows >= 0) & (rows < ROWS), rows, -1).astype(np.int64)


def rows_from_ring(ring: np.ndarray, order: str) -> np.ndarray:
    """Row of each point from its ring field under ``order``; -1 for ring values outside 0..15."""
    ring = np.asarray(ring).astype(np.int64)
    ok = (ring >= 0) & (ring < ROWS)
    elev = RING_ELEV_DEG[order][np.where(ok, ring, 0)]
    return np.where(ok, np.rint((TOP - elev) / STEP), -1).astype(np.int64)


def detect_ring_order(xyz: np.ndarray, ring: np.ndarray) -> str | None:
    """The ring order whose elevations best match the points' own (median error under one
    ring step), or None when none fits (then rows come from elevation)."""
    ring = np.asarray(ring).astype(np.int64)
    ok = (ring >= 0) & (ring < ROWS) & np.isfinite(xyz).all(1) & (np.linalg.norm(xyz, axis=1) > 1e-6)
    if not ok.any():
        return None
    el = elevation_deg(xyz[ok])
    errs = {o: float(np.median(np.abs(el - table[ring[ok]]))) for o, table in RING_ELEV_DEG.items()}
    best = min(errs, key=errs.get)
    return best if errs[best] < STEP / 2 else None


def depth_map(xyz: np.ndarray, intensity: np.ndarray, rows: np.ndarray, max_range_m: float) -> np.ndarray:
    """``float32 [2, 16, 450]`` from points ``xyz [N, 3]``, their reflectivity ``[N]`` (0..255)
    and row ``[N]`` (-1 = drop)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    intensity = np.asarray(intensity, dtype=np.float64)
    rng = np.linalg.norm(xyz, axis=1)
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    cols = np.floor((90.0 - az) / COL_STEP)
    keep = (np.isfinite(rng) & (rng > 1e-6) & np.isfinite(intensity) & (rows >= 0) & (rows < ROWS)
            & (az > -90.0) & (az <= 90.0) & (cols >= 0) & (cols < COLS))
    cell = (rows[keep] * COLS + cols[keep]).astype(np.int64)
    rng, refl = rng[keep], intensity[keep]
    # nearest wins: sort by (cell, range) and keep each cell's first point
    order = np.lexsort((rng, cell))
    first = np.unique(cell[order], return_index=True)[1]
    pick = order[first]
    out = np.zeros((2, ROWS * COLS), dtype=np.float32)
    out[0, cell[pick]] = np.clip(rng[pick] / max_range_m, 0.0, 1.0)
    out[1, cell[pick]] = np.clip(refl[pick] / 255.0, 0.0, 1.0)
    return out.reshape(2, ROWS, COLS)
