"""The paper's five feature extractors, written as the appendix tables.

Each table row is one conv layer (kernel, stride, padding, the paper's "output size")
with BatchNorm and ReLU, followed by the max-pool the table's caption names. A single
module, :class:`Extractor`, builds any table, so every network shares one definition of
each extractor. The ``size`` column is kept so that the tests check every layer
against the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

Pair = tuple[int, int]


@dataclass(frozen=True)
class Pool:
    k: Pair
    s: Pair
    p: Pair = (0, 0)


@dataclass(frozen=True)
class Conv:
    out: int
    k: Pair
    s: Pair
    p: Pair
    size: tuple[int, int, int]  # the appendix's output size (C, H, W), after conv+BN+ReLU
    pool: Pool | None = None  # the pool that follows this conv, from the table's caption


@dataclass(frozen=True)
class ExtractorSpec:
    name: str
    in_shape: tuple[int, int, int]  # (C, H, W)
    convs: tuple[Conv, ...]
    out_dim: int  # the table's "vectorize" (or "linear") size
    linear: bool = False  # LiDAR_full ends in a 768 x 512 linear layer


_P2 = Pool((2, 2), (2, 2))
_P12 = Pool((1, 2), (1, 2))

# LiDAR Expert, on a 150-column (60 degree) crop. "The first 4 conv layers are followed
# by a 2x2 maxpooling with a stride of 2. An 1x2 maxpooling with a stride of (1,2)
# follows the conv5 layer."
LIDAR_EXPERT = ExtractorSpec(
    "LiDAR Expert",
    (2, 16, 150),
    (
        Conv(16, (3, 5), (1, 1), (1, 1), (16, 16, 148), _P2),
        Conv(32, (3, 5), (1, 1), (1, 1), (32, 8, 72), _P2),
        Conv(64, (3, 5), (1, 1), (1, 1), (64, 4, 34), _P2),
        Conv(96, (3, 4), (1, 1), (1, 1), (96, 2, 16), _P2),
        Conv(128, (3, 3), (1, 1), (1, 1), (128, 1, 8), _P12),
    ),
    512,
)

# LiDAR Gating Network / LiDAR feature extractor in the Main Gating Network, on the full
# 450-column scan. "A 2x2 maxpooling with a stride of 2 follows the conv2 and conv3 layer."
LIDAR_GATE = ExtractorSpec(
    "LiDAR Gating Network",
    (2, 16, 450),
    (
        Conv(16, (1, 1), (2, 27), (2, 6), (16, 10, 18)),
        Conv(32, (5, 7), (1, 3), (1, 2), (32, 8, 6), _P2),
        Conv(64, (3, 4), (1, 1), (1, 1), (64, 4, 2), _P2),
    ),
    128,
)

# Camera Expert. "The conv1,2,4,5,6 layers are followed by a 2x2 maxpooling with a
# stride of 2. A 3x3 maxpooling with a stride of 2 follows the conv3 layer." That pool
# needs padding 1 to give conv4's 8 x 12 (docs/design.md section 4).
CAMERA_EXPERT = ExtractorSpec(
    "Camera Expert",
    (3, 120, 192),
    (
        Conv(16, (4, 4), (2, 2), (1, 1), (16, 60, 96), _P2),
        Conv(32, (3, 3), (1, 1), (1, 1), (32, 30, 48), _P2),
        Conv(64, (2, 3), (1, 1), (1, 1), (64, 16, 24), Pool((3, 3), (2, 2), (1, 1))),
        Conv(96, (3, 3), (1, 1), (1, 1), (96, 8, 12), _P2),
        Conv(128, (3, 3), (1, 1), (1, 1), (128, 4, 6), _P2),
        Conv(256, (3, 2), (1, 1), (1, 1), (256, 2, 4), _P2),
    ),
    512,
)

# Camera feature extractor in the Main Gating Network. "The conv2,3 layers are followed
# by a 2x2 maxpooling with a stride of 2."
CAMERA_GATE = ExtractorSpec(
    "Camera feature extractor in Main Gating Network",
    (3, 120, 192),
    (
        Conv(16, (1, 1), (10, 10), (1, 1), (16, 13, 20)),
        Conv(32, (5, 4), (2, 2), (1, 1), (32, 6, 10), _P2),
        Conv(64, (4, 4), (1, 1), (1, 1), (64, 2, 4), _P2),
    ),
    128,
)

# LiDAR_full expert in the LiDAR only network (and in the stage 2.1 network). "The first
# four conv layers are followed by a 2x2 maxpooling with a stride of 2. An 1x2
# maxpooling with a stride of (1,2) follows the conv5 layer." Then linear 768 x 512.
LIDAR_FULL = ExtractorSpec(
    "LiDAR_full expert",
    (2, 16, 450),
    (
        Conv(16, (3, 10), (1, 2), (1, 1), (16, 16, 222), _P2),
        Conv(32, (3, 8), (1, 1), (1, 1), (32, 8, 106), _P2),
        Conv(64, (3, 6), (1, 1), (1, 1), (64, 4, 50), _P2),
        Conv(96, (3, 4), (1, 1), (1, 1), (96, 2, 24), _P2),
        Conv(128, (3, 3), (1, 1), (1, 1), (128, 1, 12), _P12),
    ),
    512,
    linear=True,
)

SPECS = {s.name: s for s in (LIDAR_EXPERT, LIDAR_GATE, CAMERA_EXPERT, CAMERA_GATE, LIDAR_FULL)}


class Extractor(nn.Module):
    """conv -> BN -> ReLU (-> max-pool) per table row, then flatten (and LiDAR_full's linear).

    Input ``[B, C, H, W]`` float, already normalised; output ``[B, out_dim]``.
    """

    def __init__(self, spec: ExtractorSpec) -> None:
        super().__init__()
        self.spec = spec
        layers: list[nn.Module] = []
        cin = spec.in_shape[0]
        for c in spec.convs:
            # No conv bias: BatchNorm's shift makes it redundant.
            layers += [nn.Conv2d(cin, c.out, c.k, c.s, c.p, bias=False), nn.BatchNorm2d(c.out), nn.ReLU(inplace=True)]
            if c.pool is not None:
                layers.append(nn.MaxPool2d(c.pool.k, c.pool.s, c.pool.p))
            cin = c.out
        self.body = nn.Sequential(*layers)
        flat = spec.convs[-1].out * _pooled_hw(spec)
        self.linear = nn.Linear(flat, spec.out_dim) if spec.linear else None
        if not spec.linear and flat != spec.out_dim:
            raise ValueError(f"{spec.name}: the table flattens to {flat}, not its vectorize size {spec.out_dim}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.body(x).flatten(1)
        return self.linear(x) if self.linear is not None else x


def _out(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


def _pooled_hw(spec: ExtractorSpec) -> int:
    """H x W after the last pool, from the table alone (no dummy forward pass)."""
    _, h, w = spec.in_shape
    for c in spec.convs:
        h, w = _out(h, c.k[0], c.s[0], c.p[0]), _out(w, c.k[1], c.s[1], c.p[1])
        if c.pool is not None:
            h, w = _out(h, c.pool.k[0], c.pool.s[0], c.pool.p[0]), _out(w, c.pool.k[1], c.pool.s[1], c.pool.p[1])
    return h * w
