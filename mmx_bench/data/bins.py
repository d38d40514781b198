"""The paper's seven steering bins (docs/design.md section 5), with no heavy imports.

The balanced sampler, the importers' reports and ``mmx-bench data show`` all bin with these.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class SteerBin(NamedTuple):
    label: str
    lo: float
    hi: float


# docs/design.md section 5: the paper's 7 categories; the exactly-zero bin is |y| < 1e-6
STEER_BINS = (
    SteerBin("[-1, -0.67)", -1.0, -0.67),
    SteerBin("[-0.67, -0.33)", -0.67, -0.33),
    SteerBin("[-0.33, 0)", -0.33, 0.0),
    SteerBin("0", 0.0, 0.0),
    SteerBin("(0, 0.33]", 0.0, 0.33),
    SteerBin("(0.33, 0.67]", 0.33, 0.67),
    SteerBin("(0.67, 1]", 0.67, 1.0),
)
ZERO_EPS = 1e-6


def steer_bin(steer: np.ndarray) -> np.ndarray:
    """Bin index 0..6 of each steering value (left bins closed below, right bins closed above)."""
    y = np.asarray(steer, dtype=np.float64)
    left = np.digitize(y, [-0.67, -0.33])  # 0, 1, 2 for y < 0
    right = 4 + np.digitize(y, [0.33, 0.67], right=True)  # 4, 5, 6 for y > 0
    return np.where(np.abs(y) < ZERO_EPS, 3, np.where(y < 0, left, right)).astype(np.int64)


def bin_counts(steer: np.ndarray) -> np.ndarray:
    return np.bincount(steer_bin(steer), minlength=len(STEER_BINS))


# The paper's histogram of its training data over these bins (section IV-B), in percent.
PAPER_BIN_PERCENT = (16.7, 4.8, 22.2, 34.5, 3.5, 6.7, 11.7)


def distance_from_paper(steer: np.ndarray) -> float:
    """Total variation between the steering histogram of ``steer`` and the paper's (0 = the same, 1 = disjoint)."""
    counts = bin_counts(np.asarray(steer))
    paper = np.asarray(PAPER_BIN_PERCENT) / sum(PAPER_BIN_PERCENT)
    return float(0.5 * np.abs(counts / max(counts.sum(), 1) - paper).sum())
