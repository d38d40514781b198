"""The Lightning side of the data: one ``LightningDataModule`` over a dataset's splits, batched by
:mod:`mmx_bench.data.batches` (the paper's balanced sampling for training, every sample in order else)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader

from mmx_bench.data.batches import BalancedSampler, DriveDataset, batch_loader
from mmx_bench.data.format import Dataset, open_dataset


class DriveDataModule(L.LightningDataModule):
    """Train: the paper's balanced sampling, K per bin per epoch. Val/test: every sample in order."""

    def __init__(self, path: str | Path, batch_size: int, samples_per_bin: int, seed: int, num_workers: int = 0,
                 eval_batch_size: int = 128) -> None:
        super().__init__()
        self.path = Path(path)
        self.dataset: Dataset = open_dataset(self.path)
        self.batch_size, self.samples_per_bin, self.seed = batch_size, samples_per_bin, seed
        self.num_workers, self.eval_batch_size = num_workers, eval_batch_size
        self._sets: dict[str, DriveDataset] = {}

    @property
    def fingerprint(self) -> str:
        return self.dataset.fingerprint

    def data(self, split: str) -> DriveDataset:
        if split not in self._sets:
            self._sets[split] = DriveDataset(self.path, split)
        return self._sets[split]

    def _loader(self, split: str, batch_size: int, sampler: torch.utils.data.Sampler | None) -> DataLoader:
        return batch_loader(self.data(split), batch_size, sampler, self.num_workers)

    def train_sampler(self) -> BalancedSampler:
        return BalancedSampler(self.dataset.split("train").steer, self.samples_per_bin, self.seed)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", self.batch_size, self.train_sampler())

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", self.eval_batch_size, None)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", self.eval_batch_size, None)
