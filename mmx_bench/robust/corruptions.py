"""Seeded corruptions of the raw test batch at severities 1-5 (docs/design.md section 8c).

A corruption is one small function ``f(raw, level, src) -> raw`` on the raw inputs of section 1
(``cams uint8 [B, 3, 3, 120, 192]``, ``lidar float32 [B, 2, 16, 450]`` in [0, 1]), registered under
its name in :data:`CORRUPTIONS`; :data:`SCALES` gives its level at each severity. Camera
corruptions act on all three cameras, LiDAR corruptions on the whole scan.

Every random draw of a sample is a pure function of (dataset fingerprint, split, corruption,
sample index), the way :func:`mmx_bench.sensors.eval_camera_choice` draws case 1's camera: every
network sees exactly the same corrupted bytes, whatever the batch size or order. The draws do not
depend on the severity either: a higher severity scales the same noise, grows the same patch
around the same centre, drops a superset of the same rings and points, so a severity's damage
contains the one below it (the tests check that the scale is monotone).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mmx_bench.io import short_digest
from mmx_bench.sensors import CAM_H, CAM_W, CAMS_SHAPE, LIDAR_COLS, LIDAR_RINGS, N_CAMS, keyed_uniform_int

SEVERITIES = (1, 2, 3, 4, 5)
# Bump when a corruption function changes what it does: robustness runs carry the digest of this
# and the table below (tag mmx.robustness), and the report reads only runs of the present one.
VERSION = 1

# name: (sensor, what the level means, its level at severities 1..5)
SCALES: dict[str, tuple[str, str, tuple[float, ...]]] = {
    "cam_noise": ("camera", "Gaussian noise sigma, fraction of full scale (ImageNet-C's)",
                  (0.08, 0.12, 0.18, 0.26, 0.38)),
    "cam_brightness": ("camera", "added brightness, fraction of full scale, saturating (over-exposure)",
                       (0.1, 0.2, 0.3, 0.4, 0.5)),
    "cam_blur": ("camera", "horizontal motion blur, box length in pixels", (3, 5, 9, 15, 21)),
    "cam_occlusion": ("camera", "one opaque square per camera, fraction of the image's area",
                      (0.02, 0.05, 0.1, 0.2, 0.35)),
    "cam_stale": ("camera", "frames from this many steps (0.2 s each) earlier", (1, 2, 4, 8, 16)),
    "lidar_rings": ("lidar", "rings (of 16) without returns", (1, 2, 4, 8, 12)),
    "lidar_points": ("lidar", "fraction of cells without a return", (0.1, 0.25, 0.4, 0.6, 0.8)),
    "lidar_range_noise": ("lidar", "Gaussian range noise sigma in metres, on returns", (0.03, 0.06, 0.12, 0.25, 0.5)),
    "lidar_spurious": ("lidar", "fraction of cells with a spurious return 0.2-2 m away (dust, spray)",
                       (0.01, 0.02, 0.05, 0.1, 0.2)),
    "lidar_stale": ("lidar", "a scan from this many steps (0.2 s each) earlier", (1, 2, 4, 8, 16)),
    "lidar_nonfinite": ("lidar", "fraction of the columns, all rings, read as NaN, +inf or -inf",
                        (0.02, 0.05, 0.1, 0.25, 0.5)),
}


@dataclass(frozen=True)
class Raw:
    """Raw inputs of a batch (docs/design.md section 1) and the split's sample index of each row."""

    cams: torch.Tensor  # uint8 [B, 3, 3, 120, 192]
    lidar: torch.Tensor  # float32 [B, 2, 16, 450]
    index: np.ndarray  # int64 [B]


class Source:
    """The split a batch comes from: the keys of every draw, the LiDAR's range, and its time order.

    ``map_id`` and ``time`` put the samples of each map (one continuous drive) in order, so
    :meth:`earlier` finds the frame k steps before a sample within its own map (the map's first
    frame at most); ``read(indices)`` returns those samples' raw inputs as the loader reads them.
    """

    def __init__(self, fingerprint: str, split: str, max_range_m: float, map_id: np.ndarray, time: np.ndarray,
                 read: Callable[[np.ndarray], Raw]) -> None:
        if not max_range_m > 0:
            raise ValueError(f"max_range_m {max_range_m!r}: expected a positive range in metres")
        self.fingerprint, self.split, self.max_range_m, self.read = fingerprint, split, float(max_range_m), read
        map_id, time = np.asarray(map_id), np.asarray(time)
        self.order = np.lexsort((time, map_id))  # by map, then time
        self.pos = np.empty(len(self.order), dtype=np.int64)
        self.pos[self.order] = np.arange(len(self.order))
        self.first = np.searchsorted(map_id[self.order], map_id)  # each sample's map starts here in ``order``

    @classmethod
    def of(cls, path: str | Path, split: str) -> Source:
        """The source of a dataset folder's split, reading earlier frames through :class:`DriveDataset`."""
        from mmx_bench.data.batches import DriveDataset
        from mmx_bench.data.format import open_dataset

        ds = open_dataset(path)
        s, data = ds.split(split), DriveDataset(path, split)

        def read(index: np.ndarray) -> Raw:
            b = data.__getitems__(list(index))
            return Raw(b["cams"], b["lidar"], np.asarray(index, dtype=np.int64))

        return cls(ds.fingerprint, split, ds.max_range_m, s.map_id, s.time, read)

    def earlier(self, index: np.ndarray, k: int) -> np.ndarray:
        """The sample k steps before each of ``index`` in its map's time order (clamped at the map's start)."""
        index = np.asarray(index, dtype=np.int64)
        return self.order[np.maximum(self.pos[index] - int(k), self.first[index])]

    def draws(self, name: str, index: np.ndarray) -> list[np.random.Generator]:
        """One generator per sample, a pure function of (dataset, split, corruption, sample): never of the
        severity, the batch or the network."""
        seeds = keyed_uniform_int(("corrupt", name, self.fingerprint, self.split), index, 2**63)
        return [np.random.Generator(np.random.PCG64(int(s))) for s in seeds]

    def uniform(self, name: str, index: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        return np.stack([g.random(shape, dtype=np.float32) for g in self.draws(name, index)])

    def normal(self, name: str, index: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        return np.stack([g.standard_normal(shape, dtype=np.float32) for g in self.draws(name, index)])


Corruption = Callable[[Raw, float, Source], Raw]
CORRUPTIONS: dict[str, Corruption] = {}


def _register(fn: Corruption) -> Corruption:
    if fn.__name__ not in SCALES:
        raise ValueError(f"corruption {fn.__name__!r} has no severity scale: expected one of {list(SCALES)}")
    CORRUPTIONS[fn.__name__] = fn
    return fn


def _pixels(x: torch.Tensor) -> torch.Tensor:
    return x.round().clamp_(0, 255).to(torch.uint8)


# --- cameras ----------------------------------------------------------------------------
@_register
def cam_noise(x: Raw, level: float, src: Source) -> Raw:
    z = torch.from_numpy(src.normal("cam_noise", x.index, CAMS_SHAPE))
    return dataclasses.replace(x, cams=_pixels(z.mul_(255.0 * level).add_(x.cams)))


@_register
def cam_brightness(x: Raw, level: float, src: Source) -> Raw:
    add = round(255 * level)  # a saturating add in uint8: min(x + add, 255)
    return dataclasses.replace(x, cams=x.cams.clamp(max=255 - add) + add)


@_register
def cam_blur(x: Raw, level: float, src: Source) -> Raw:
    """A horizontal box blur (the image smeared as the truck turns); edges repeat the border pixel. A box
    sum is a difference of running sums, whatever its length."""
    n = int(level) // 2
    rows = x.cams.flatten(0, 3).float()  # [B * 3 * 3 * H, W]; running sums of pixels stay exact in float32
    padded = torch.cat([torch.zeros_like(rows[:, :1]), rows[:, :1].expand(-1, n), rows,
                        rows[:, -1:].expand(-1, n)], 1)
    run = padded.cumsum_(1)
    box = run[:, 2 * n + 1:] - run[:, : -2 * n - 1]
    return dataclasses.replace(x, cams=_pixels(box.mul_(1.0 / (2 * n + 1))).reshape(x.cams.shape))


@_register
def cam_occlusion(x: Raw, level: float, src: Source) -> Raw:
    """One square of one grey per camera (dirt on the lens), its centre and grey drawn per sample and camera."""
    u = torch.from_numpy(src.uniform("cam_occlusion", x.index, (N_CAMS, 3)))  # centre row, centre column, grey
    half = 0.5 * float(np.sqrt(level * CAM_H * CAM_W))
    rows, cols = torch.arange(CAM_H) + 0.5, torch.arange(CAM_W) + 0.5
    in_r = ((rows - u[..., 0:1] * CAM_H).abs() < half)  # [B, 3, H]
    in_c = ((cols - u[..., 1:2] * CAM_W).abs() < half)  # [B, 3, W]
    patch = (in_r[..., :, None] & in_c[..., None, :])[:, :, None]  # [B, 3, 1, H, W]
    grey = _pixels(255.0 * u[..., 2])[:, :, None, None, None]
    return dataclasses.replace(x, cams=torch.where(patch, grey, x.cams))


@_register
def cam_stale(x: Raw, level: float, src: Source) -> Raw:
    """Every camera shows its frame from ``level`` steps earlier (a stalled capture pipeline)."""
    return dataclasses.replace(x, cams=src.read(src.earlier(x.index, int(level))).cams)


# --- LiDAR ------------------------------------------------------------------------------
@_register
def lidar_rings(x: Raw, level: float, src: Source) -> Raw:
    """``level`` rings, drawn per sample, return nothing (0 in both channels, as a cell without a return)."""
    u = src.uniform("lidar_rings", x.index, (LIDAR_RINGS,))
    rank = np.argsort(np.argsort(u, axis=1), axis=1)  # the same order at every severity
    keep = torch.from_numpy(rank >= int(level))[:, None, :, None]
    return dataclasses.replace(x, lidar=x.lidar * keep)


@_register
def lidar_points(x: Raw, level: float, src: Source) -> Raw:
    u = torch.from_numpy(src.uniform("lidar_points", x.index, (LIDAR_RINGS, LIDAR_COLS)))
    return dataclasses.replace(x, lidar=x.lidar * (u >= level)[:, None])


@_register
def lidar_range_noise(x: Raw, level: float, src: Source) -> Raw:
    """Gaussian noise on the range of every return, in metres; a cell without a return stays empty."""
    z = torch.from_numpy(src.normal("lidar_range_noise", x.index, (LIDAR_RINGS, LIDAR_COLS)))
    r = x.lidar[:, 0]
    noisy = torch.where(r > 0, (r + level / src.max_range_m * z).clamp(0.0, 1.0), r)
    return dataclasses.replace(x, lidar=torch.stack([noisy, x.lidar[:, 1]], 1))


@_register
def lidar_spurious(x: Raw, level: float, src: Source) -> Raw:
    """Near returns 0.2-2 m away with low reflectivity in a ``level`` fraction of cells; a cell keeps its
    nearest return (docs/design.md section 1), so a spurious one wins where it is nearer or the cell was empty."""
    u = torch.from_numpy(src.uniform("lidar_spurious", x.index, (3, LIDAR_RINGS, LIDAR_COLS)))
    near = (0.2 + 1.8 * u[:, 1]) / src.max_range_m
    r = x.lidar[:, 0]
    hit = (u[:, 0] < level) & ((r == 0) | (near < r))
    return dataclasses.replace(x, lidar=torch.stack([torch.where(hit, near, r),
                                                     torch.where(hit, 0.2 * u[:, 2], x.lidar[:, 1])], 1))


@_register
def lidar_stale(x: Raw, level: float, src: Source) -> Raw:
    """The scan from ``level`` steps earlier (a stalled driver)."""
    return dataclasses.replace(x, lidar=src.read(src.earlier(x.index, int(level))).lidar)


@_register
def lidar_nonfinite(x: Raw, level: float, src: Source) -> Raw:
    """A block of columns, all rings and both channels, reads NaN, +inf or -inf (drawn per sample); the
    networks read them as "no return" at their input boundary (``nets.base.read_inputs``). Cameras are
    uint8 and cannot hold a non-finite value."""
    u = torch.from_numpy(src.uniform("lidar_nonfinite", x.index, (2,)))  # centre column, which value
    value = torch.tensor([float("nan"), float("inf"), float("-inf")])[(u[:, 1] * 3).long().clamp_(0, 2)]
    cols = torch.arange(LIDAR_COLS) + 0.5
    block = (cols[None, :] - u[:, :1] * LIDAR_COLS).abs() < 0.5 * level * LIDAR_COLS  # [B, 450]
    return dataclasses.replace(x, lidar=torch.where(block[:, None, None, :], value[:, None, None, None], x.lidar))


# --- applying them ------------------------------------------------------------------------
def check(name: str, severity: int) -> None:
    if name not in CORRUPTIONS:
        raise ValueError(f"corruption {name!r}: expected one of {list(CORRUPTIONS)}")
    if severity not in SEVERITIES:
        raise ValueError(f"severity {severity!r}: expected one of {list(SEVERITIES)}")


def corrupt(x: Raw, name: str, severity: int, src: Source) -> Raw:
    """``x`` under corruption ``name`` at ``severity`` (1-5); ``x`` itself is left as it was."""
    check(name, severity)
    return CORRUPTIONS[name](x, SCALES[name][2][severity - 1], src)


def corrupted(loader: Iterable[dict[str, torch.Tensor]], name: str, severity: int,
              src: Source) -> Iterator[dict[str, torch.Tensor]]:
    """The batches of ``loader`` with their cams and lidar corrupted: what the one evaluation loop
    (:func:`mmx_bench.evaluate.predict`) reads in place of the clean batches."""
    check(name, severity)
    for batch in loader:
        x = corrupt(Raw(batch["cams"], batch["lidar"], batch["index"].numpy()), name, severity, src)
        yield {**batch, "cams": x.cams, "lidar": x.lidar}


def sensor(name: str) -> str:
    """``camera`` or ``lidar``: the sensor a corruption degrades."""
    return SCALES[name][0]


def digest() -> str:
    """The corruptions' identity: :data:`VERSION` and :data:`SCALES` (tag ``mmx.robustness``)."""
    return short_digest([VERSION, SCALES])
