"""The teacher caches of the distillation stages (s12, s22): they hold exactly the (sample, input variant)
pairs the stage reads, and reading a pair they do not hold is an error."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from mmx_bench.config import load_stage
from mmx_bench.data.batches import BalancedSampler, balanced_indices
from mmx_bench.sensors import eval_camera_choice, train_draws
from mmx_bench.train.caches import read_pairs
from mmx_bench.train.modules import cached, slot_inputs, stage_slot, stage_slots, teacher_slot


def test_the_slots_of_a_stage_are_its_input_variants() -> None:
    assert stage_slots([0]) == [(0, -1)] and stage_slots([1, 2, 3, 4, 5]) == slot_inputs()
    assert stage_slots([0, 2]) is None
    case, cam = torch.tensor([1, 1, 2, 5]), torch.tensor([-1, 2, 0, 1])
    assert stage_slot([1, 2, 3, 4, 5], case, cam).tolist() == teacher_slot(case, cam).tolist() == [0, 3, 4, 7]
    assert slot_inputs()[4] == (2, -1) and slot_inputs()[3] == (1, 2)
    assert stage_slot([0], torch.zeros(3, dtype=torch.long), torch.tensor([-1, 0, 2])).tolist() == [0, 0, 0]


def _dm(train: int, val: int, k: int) -> SimpleNamespace:
    """A DataModule stand-in: splits of ``train`` / ``val`` frames, steering spread over every bin."""
    class Split(SimpleNamespace):
        def __len__(self) -> int:
            return len(self.steer)

    splits = {"train": Split(steer=np.linspace(-1, 1, train).round(2)), "val": Split(steer=np.zeros(val))}
    return SimpleNamespace(dataset=SimpleNamespace(split=splits.__getitem__), samples_per_bin=k, fingerprint="f" * 64)


def test_the_cache_plans_exactly_the_pairs_the_stage_reads() -> None:
    dm = _dm(240, 24, 8)
    pairs = read_pairs(load_stage("s22"), dm, seed=3, epochs=2, split="train")
    want = set()
    for epoch in range(2):
        idx = torch.from_numpy(balanced_indices(dm.dataset.split("train").steer, 8, 3, epoch))
        case, cam = train_draws(3, epoch, idx, [1, 2, 3, 4, 5])
        want |= set(zip(idx.tolist(), stage_slot([1, 2, 3, 4, 5], case, cam).tolist(), strict=True))
    assert {tuple(p) for p in pairs.tolist()} == want and len(pairs) == len(want)
    val = read_pairs(load_stage("s22"), dm, seed=3, epochs=2, split="val")
    assert len(val) == 24 * 5 and set(val[:, 1].tolist()) <= set(range(8))  # each sample once per case
    assert read_pairs(load_stage("s12"), dm, seed=3, epochs=2, split="val")[:, 1].tolist() == [0] * 24


def test_reading_a_pair_the_cache_did_not_plan_is_an_error() -> None:
    table = torch.full((4, 8, 3), float("nan"))  # [samples, slots, teacher logits]
    table[1, 2] = 1.0
    assert cached(table, torch.tensor([1]), torch.tensor([2])).tolist() == [[1.0] * 3]
    with pytest.raises(RuntimeError, match=r"teacher cache has no entry for samples \[3\]"):
        cached(table, torch.tensor([1, 3]), torch.tensor([2, 2]))


def test_every_pair_a_rank_of_ddp_reads_is_planned() -> None:
    """What Lightning feeds the steps: each rank's share of the epoch's draw (padded), and validation in
    each case with the sample's fixed camera (case 1: slot camera + 1)."""
    dm, cases = _dm(240, 24, 8), [1, 2, 3, 4, 5]
    planned = {tuple(p) for p in read_pairs(load_stage("s22"), dm, seed=3, epochs=2, split="train").tolist()}
    for rank in range(3):
        sampler = BalancedSampler(dm.dataset.split("train").steer, 8, 3, num_replicas=3, rank=rank)
        for epoch in range(2):
            sampler.set_epoch(epoch)
            idx = torch.tensor(list(sampler))
            case, cam = train_draws(3, epoch, idx, cases)
            assert set(zip(idx.tolist(), stage_slot(cases, case, cam).tolist(), strict=True)) <= planned
    val = {tuple(p) for p in read_pairs(load_stage("s22"), dm, seed=3, epochs=2, split="val").tolist()}
    cam = eval_camera_choice(dm.fingerprint, "val", torch.arange(24))
    assert {(i, int(cam[i]) + 1) for i in range(24)} | {(i, c + 2) for i in range(24) for c in (2, 3, 4, 5)} == val
