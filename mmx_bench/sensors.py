"""Sensor geometry, the paper's failure cases, and the LiDAR windows and crop.

Everything here follows docs/design.md sections 1-3. This is the one place
that knows which inputs a failure case disables: training, evaluation and the
teacher caches all call :func:`apply_failure`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import torch

# --- geometry (docs/design.md section 1) --------------------------------------------
N_CAMS = 3
CAM_NAMES = ("left", "center", "right")
CENTER_CAM = 1  # Single Camera's view, and the camera route that Table III counts for MMEN
CAM_YAW_DEG = (60.0, 0.0, -60.0)  # azimuth positive to the left, as in ROS
CAM_FOV_DEG = 60.0
CAM_H, CAM_W = 120, 192
LIDAR_RINGS, LIDAR_COLS = 16, 450
LIDAR_RING_TOP_DEG, LIDAR_RING_STEP_DEG = 15.0, 2.0  # row 0 is +15 deg
LIDAR_COL_STEP_DEG = 0.4  # column j covers azimuth (90 - 0.4 j, 90 - 0.4 (j + 1)]
SENSOR_NAMES = ("left", "center", "right", "lidar")  # the gates' index order: x1..x4
WINDOW_NAMES = ("leftmost", "left", "center", "right", "rightmost")  # step 1.1's five LiDAR windows
LIDAR_INDEX = 3  # the LiDAR among the four sensors (SENSOR_NAMES): its gate output, route and feature block

CAMS_SHAPE = (N_CAMS, 3, CAM_H, CAM_W)
LIDAR_SHAPE = (2, LIDAR_RINGS, LIDAR_COLS)


def geometry(max_range_m: float, **extra: object) -> dict:
    """A dataset manifest's ``geometry`` (part of its fingerprint): the layout every dataset shares, the LiDAR's
    range scale, and what its maker knows beside (the simulator: camera yaws, FOV and mounting heights)."""
    return {"cam_names": list(CAM_NAMES), "cam_hw": [CAM_H, CAM_W], "lidar_rings": LIDAR_RINGS,
            "lidar_cols": LIDAR_COLS, "lidar_ring_top_deg": LIDAR_RING_TOP_DEG,
            "lidar_ring_step_deg": LIDAR_RING_STEP_DEG, "lidar_col_step_deg": LIDAR_COL_STEP_DEG,
            "max_range_m": float(max_range_m), **extra}

# --- LiDAR windows (docs/design.md section 3) ---------------------------------------
WINDOW = 150  # 60 degrees of the 180-degree scan
WINDOW_STARTS = (0, 75, 150, 225, 300)
WINDOW_R = (-1.0, -0.5, 0.0, 0.5, 1.0)  # g_L value of each window, -1 = leftmost

# --- failure cases (docs/design.md section 2) ---------------------------------------
CASES = {
    0: "clean",
    1: "LiDAR on, one of {none, left, center, right} camera off",
    2: "LiDAR off",
    3: "LiDAR left 60 deg off",
    4: "LiDAR center 60 deg off",
    5: "LiDAR right 60 deg off",
}
FAILURE_CASES = (1, 2, 3, 4, 5)
PARTIAL_LIDAR_CASES = (3, 4, 5)  # the cases that disable a third of the scan
NO_CAMERA = -1  # case 1's draw that disables no camera
_LIDAR_OFF_COLS = {2: (0, LIDAR_COLS), 3: (0, 150), 4: (150, 300), 5: (300, 450)}


def lidar_off_columns(case: int) -> tuple[int, int]:
    """The LiDAR columns ``[lo, hi)`` that ``case`` disables (``(0, 0)``: none)."""
    return _LIDAR_OFF_COLS.get(check_case(case), (0, 0))


def check_case(case: int) -> int:
    if case not in CASES:
        raise ValueError(f"failure case {case!r}: expected one of {sorted(CASES)}")
    return int(case)


def failure_masks(case: torch.Tensor, cam_choice: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep-masks for a batch: cameras ``bool [B, 3]`` and LiDAR columns ``bool [B, 450]``.

    ``case`` is int64 ``[B]`` (0..5); ``cam_choice`` is int64 ``[B]`` with the camera
    that case 1 disables (0..2) or :data:`NO_CAMERA`; it is ignored for other cases.
    """
    if case.shape != cam_choice.shape or case.dim() != 1:
        raise ValueError(f"case {tuple(case.shape)} and cam_choice {tuple(cam_choice.shape)}: expected two [B] tensors")
    if bool(((case < min(CASES)) | (case > max(CASES))).any()):
        raise ValueError(f"failure case values {sorted(set(case.tolist()))}: expected values in "
                         f"{min(CASES)}..{max(CASES)}")
    dev = case.device
    cams_idx = torch.arange(N_CAMS, device=dev)
    cam_keep = ~((case == 1)[:, None] & (cam_choice[:, None] == cams_idx[None, :]))
    col = torch.arange(LIDAR_COLS, device=dev)
    lidar_keep = torch.ones(case.shape[0], LIDAR_COLS, dtype=torch.bool, device=dev)
    for c, (lo, hi) in _LIDAR_OFF_COLS.items():
        off = (case == c)[:, None] & (col >= lo)[None, :] & (col < hi)[None, :]
        lidar_keep &= ~off
    return cam_keep, lidar_keep


def apply_failure(
    cams: torch.Tensor, lidar: torch.Tensor, case: torch.Tensor, cam_choice: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero the raw inputs that ``case`` disables (before any normalisation)."""
    cam_keep, lidar_keep = failure_masks(case.to(cams.device), cam_choice.to(cams.device))
    cams = cams * cam_keep[:, :, None, None, None].to(cams.dtype)
    lidar = lidar * lidar_keep[:, None, None, :].to(lidar.dtype)
    return cams, lidar


# --- deterministic draws ---------------------------------------------------------------
# A counter-based hash (splitmix64) so that a sample's draw depends only on its keys,
# never on batch order, worker count or how many draws came before.
_M1, _M2, _GOLD = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB), np.uint64(0x9E3779B97F4A7C15)


def _mix(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        x = (x + _GOLD).astype(np.uint64)
        x = (x ^ (x >> np.uint64(30))) * _M1
        x = (x ^ (x >> np.uint64(27))) * _M2
        return x ^ (x >> np.uint64(31))


def keyed_uniform_int(keys: Sequence[int | str], index: np.ndarray | torch.Tensor, n: int) -> np.ndarray:
    """One integer in ``[0, n)`` per index, a pure function of (keys, index)."""
    h = np.uint64(0)
    for k in keys:
        kk = k if isinstance(k, int) else int.from_bytes(hashlib.sha256(str(k).encode()).digest()[:8], "little")
        h = _mix(np.asarray(h ^ np.uint64(kk & 0xFFFFFFFFFFFFFFFF), dtype=np.uint64))
    idx = np.asarray(index.cpu() if isinstance(index, torch.Tensor) else index, dtype=np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        out = _mix(_mix(idx ^ h) + h)
    return (out % np.uint64(n)).astype(np.int64)


def eval_camera_choice(fingerprint: str, split: str, index: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Case 1's disabled camera at evaluation: depends on (dataset, split, sample) only."""
    return torch.from_numpy(keyed_uniform_int(("case1", fingerprint, split), index, N_CAMS + 1) + NO_CAMERA)


def train_draws(
    seed: int, epoch: int, index: np.ndarray | torch.Tensor, cases: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Training draws: each sample's case (uniform over ``cases``) and case 1's camera."""
    cases_t = torch.tensor([check_case(c) for c in cases], dtype=torch.int64)
    pick = keyed_uniform_int(("train-case", seed, epoch), index, len(cases_t))
    cam = keyed_uniform_int(("train-cam", seed, epoch), index, N_CAMS + 1) + NO_CAMERA  # none, or a camera
    return cases_t[torch.from_numpy(pick)], torch.from_numpy(cam)


# --- LiDAR crop of G^L (docs/design.md section 3) -------------------------------------
def crop_start(g_l: torch.Tensor) -> torch.Tensor:
    """First column of the 150-column crop for g_L in [-1, 1]: round(150 (g_L + 1)). A g_L that is not
    a number (a gate fed absurd values, say a scan of 3e38) crops the centre, never an index out of range."""
    g = torch.nan_to_num(g_l.detach(), nan=0.0).clamp(-1.0, 1.0)
    return torch.round(WINDOW * (g + 1.0)).clamp_(0, LIDAR_COLS - WINDOW).long()


def crop_lidar(lidar: torch.Tensor, g_l: torch.Tensor) -> torch.Tensor:
    """Columns [s, s + 150) of each sample, ``[B, 2, 16, 450] -> [B, 2, 16, 150]``."""
    start = crop_start(g_l)
    if torch.compiler.is_exporting():
        # an exported graph (ONNX) slices by values it reads at run time: gather each sample's columns
        cols = start[:, None] + torch.arange(WINDOW, device=lidar.device)
        return lidar.gather(3, cols[:, None, None, :].expand(-1, lidar.shape[1], lidar.shape[2], -1))
    if lidar.shape[0] == 1:  # the robot's batch-1 case: a view, no gather
        return lidar[..., int(start[0]) : int(start[0]) + WINDOW]
    windows = lidar.unfold(3, WINDOW, 1)  # [B, 2, 16, 301, 150], a view
    return windows[torch.arange(lidar.shape[0], device=lidar.device), :, :, start]
