"""Batches for training and evaluation: memory-mapped reads and the paper's balanced sampling, in plain
torch (no Lightning: the drive, corruption and report processes read batches without importing it).

Batches are clean: failure masks are applied by the training and evaluation code
with :func:`mmx_bench.sensors.apply_failure` (the one masking function), using the
batch's ``index`` for the draws of :func:`mmx_bench.sensors.train_draws` and
:func:`mmx_bench.sensors.eval_camera_choice`. Cameras stay uint8 (the networks
normalise); LiDAR is converted from float16 to float32 on the fly.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler, default_collate

from mmx_bench.data.bins import STEER_BINS, steer_bin
from mmx_bench.data.format import Split, open_dataset


def balanced_indices(steer: np.ndarray, k: int, seed: int, epoch: int) -> np.ndarray:
    """K indices per non-empty bin, drawn with replacement, shuffled; a pure function of
    (steer, k, seed, epoch). An empty bin is skipped with a warning."""
    bins = steer_bin(steer)
    rng = np.random.default_rng(np.random.SeedSequence([seed, epoch, 0xBA1A]))
    picks = []
    for b, sb in enumerate(STEER_BINS):
        members = np.flatnonzero(bins == b)
        if len(members) == 0:
            warnings.warn(f"steering bin {sb.label} is empty: skipped in balanced sampling", stacklevel=2)
            continue
        picks.append(members[rng.integers(0, len(members), k)])
    if not picks:
        raise ValueError("balanced sampling: no samples at all")
    return rng.permutation(np.concatenate(picks)).astype(np.int64)


class BalancedSampler(DistributedSampler):
    """An epoch's balanced draw, split across ranks like DistributedSampler.

    Subclassing DistributedSampler tells Lightning not to wrap it under DDP, and
    Lightning calls :meth:`set_epoch` every epoch, so the draw depends only on
    (seed, epoch) and every rank takes a disjoint, equally long share of it.
    """

    def __init__(self, steer: np.ndarray, k: int, seed: int, num_replicas: int | None = None,
                 rank: int | None = None) -> None:
        if num_replicas is None:
            num_replicas = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
        if rank is None:
            rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
        self.steer, self.k = np.asarray(steer), int(k)
        self.n_draw = len(balanced_indices(self.steer, self.k, seed, 0))
        super().__init__(range(self.n_draw), num_replicas=num_replicas, rank=rank, shuffle=False, seed=seed)
        self.num_samples = math.ceil(self.n_draw / self.num_replicas)
        self.total_size = self.num_samples * self.num_replicas

    def __iter__(self):
        idx = balanced_indices(self.steer, self.k, self.seed, self.epoch)
        idx = np.resize(idx, self.total_size)  # pad by wrapping so every rank gets as many
        return iter(idx[self.rank : self.total_size : self.num_replicas].tolist())

    def __len__(self) -> int:
        return self.num_samples


class DriveDataset(torch.utils.data.Dataset):
    """One split as torch samples ``{"cams", "lidar", "steer", "index"}``.

    The memory maps are opened lazily per process (DataLoader workers reopen them
    instead of pickling arrays). :meth:`__getitems__` reads a whole batch with one
    sorted fancy-indexed read per field.
    """

    def __init__(self, path: str | Path, split: str) -> None:
        self.path, self.split_name = Path(path), split
        self._split: Split | None = None
        self.n = len(self.arrays)

    @property
    def arrays(self) -> Split:
        if self._split is None:
            self._split = open_dataset(self.path).split(self.split_name)
        return self._split

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_split": None}

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([i]).items()}

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """The batch of ``indices``, already collated (``batch_loader`` passes it through as is)."""
        idx = np.asarray(indices, dtype=np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n):
            raise IndexError(f"{self.path}/{self.split_name}: index out of range 0..{self.n - 1}")
        order = np.argsort(idx, kind="stable")  # sorted reads walk the files forwards
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        s, sidx = self.arrays, idx[order]
        return {"cams": torch.from_numpy(s.cams[sidx][inv]),
                "lidar": torch.from_numpy(s.lidar[sidx][inv].astype(np.float32)),
                "steer": torch.from_numpy(s.steer[sidx][inv].astype(np.float32)),
                "index": torch.from_numpy(idx)}


def collate_batch(batch: dict[str, torch.Tensor] | list) -> dict[str, torch.Tensor]:
    """A batch from :meth:`DriveDataset.__getitems__` is collated already: no second copy."""
    return batch if isinstance(batch, dict) else default_collate(batch)


def batch_loader(data: DriveDataset, batch_size: int, sampler: torch.utils.data.Sampler | None = None,
                 num_workers: int = 0) -> DataLoader:
    """The DataLoader every reader of a split uses: one batched read per batch, no re-collation."""
    return DataLoader(data, batch_size=batch_size, sampler=sampler, shuffle=False, collate_fn=collate_batch,
                      num_workers=num_workers, persistent_workers=num_workers > 0,
                      pin_memory=torch.cuda.is_available())
