"""Pictures of a dataset, so a person can see it is sane: a montage and a histogram."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mmx_bench.data.format import Dataset
from mmx_bench.data.bins import STEER_BINS, bin_counts, steer_bin


def pick_frames(steer: np.ndarray, n: int) -> np.ndarray:
    """Frames spread over the steering bins (hard left ... hard right), in bin order."""
    bins = steer_bin(steer)
    picks = []
    for b in range(len(STEER_BINS)):
        members = np.flatnonzero(bins == b)
        if len(members):
            picks.append(members[len(members) // 2])
    picks = picks[:n]
    rest = np.setdiff1d(np.linspace(0, len(steer) - 1, n).astype(int), picks)
    return np.array(sorted(picks + list(rest[: n - len(picks)]), key=lambda i: steer[i]))


def _lidar_rows(channel: np.ndarray, cmap: str, width: int) -> np.ndarray:
    """A LiDAR channel [16, 450] as an RGB strip [48, width] (rows x3, columns x2, cropped)."""
    return plt.get_cmap(cmap)(np.repeat(np.repeat(channel, 3, 0), 2, 1)[:, :width])[..., :3]


def montage(ds: Dataset, split: str, out: Path, n: int = 6) -> Path:
    """Per frame: the three cameras side by side, LiDAR range and reflectivity under them,
    and the steering command as an arrow (right = +1)."""
    sp = ds.split(split)
    frames = pick_frames(np.asarray(sp.steer), min(n, len(sp)))
    fig, axes = plt.subplots(len(frames), 1, figsize=(12, 3.4 * len(frames)), squeeze=False)
    for ax, i in zip(axes[:, 0], frames, strict=True):
        cams = np.concatenate(list(np.asarray(sp.cams[i]).transpose(0, 2, 3, 1)), axis=1)  # [H, 3W, 3]
        lid = np.asarray(sp.lidar[i], dtype=np.float32)
        width = cams.shape[1]
        rng_img = _lidar_rows(np.where(lid[0] > 0, 1.0 - lid[0] ** 0.5, 0.0), "viridis", width)  # near = bright
        refl_img = _lidar_rows(np.clip(lid[1] * 2.5, 0, 1), "magma", width)
        pad = np.ones((4, width, 3))
        ax.imshow(np.concatenate([cams / 255.0, pad, rng_img, pad, refl_img], axis=0))
        y = float(sp.steer[i])
        cx, cy = width / 2, 20
        ax.annotate("", xy=(cx + 80 * y, cy), xytext=(cx, cy),
                    arrowprops={"arrowstyle": "-|>", "color": "red", "lw": 3})
        ax.set_title(f"{split}[{i}]  map {int(sp.map_id[i])}  steer {y:+.2f}  "
                     "(cameras left | center | right; LiDAR range, reflectivity)", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def histogram(ds: Dataset, out: Path) -> Path:
    """Steering histogram per split with the 7 bins' counts."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for name in ds.splits:
        steer = np.asarray(ds.split(name).steer)
        axes[0].hist(steer, bins=81, range=(-1, 1), histtype="step", label=f"{name} ({len(steer)})", density=True)
        counts = bin_counts(steer)
        axes[1].plot(range(len(STEER_BINS)), counts / max(len(steer), 1), "o-", label=name)
    axes[0].set(xlabel="steer (-1 left, +1 right)", ylabel="density", title="steering commands")
    axes[0].legend()
    axes[1].set_xticks(range(len(STEER_BINS)), [b.label for b in STEER_BINS], rotation=30)
    axes[1].set(ylabel="fraction", title="the paper's 7 bins")
    axes[1].legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
