"""The frozen-part caches of stages s13 and s3: the cached outputs give the network's own forward, and a
split is cached only where it is read more often than the cache computes it."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from mmx_bench.config import load_profile, load_stage
from mmx_bench.nets import create_network, list_networks
from mmx_bench.train.caches import frozen_cache_splits
from mmx_bench.train.modules import slot_inputs, stage_slot, stage_slots, teacher_slot
from tests.test_networks import MMEN_PARTS, batch, count_calls

CACHEABLE = [n for n in list_networks() if create_network(n).FROZEN_PARTS]


def test_the_cacheable_networks_are_lidar_gating_and_mmen() -> None:
    assert CACHEABLE == ["lidar_gating", "mmen", "mmen_top2"]


@pytest.mark.parametrize("nid", CACHEABLE)
def test_reading_the_frozen_parts_outputs_gives_the_networks_own_forward(nid: str) -> None:
    torch.manual_seed(0)
    net = create_network(nid).eval()
    cams, lidar = batch(9, seed=2)
    with torch.no_grad():
        want = net.forward_aux(cams, lidar)
        cached = net.frozen_parts(cams, lidar)
        calls = count_calls(net, [p for p in MMEN_PARTS if p in dict(net.named_modules())])
        got = net.forward_aux(cams, lidar, cached=cached)
    assert set(cached) == ({"g_l"} if nid == "lidar_gating" else {"gate_logits", "g_l"})
    assert calls.get("main_gate", []) == [] and calls["lidar_gate"] == []  # the frozen parts do not run
    torch.testing.assert_close(got["steer"], want["steer"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got["g_l"], want["g_l"], equal_nan=True)


def test_the_slots_of_a_stage_are_its_input_variants() -> None:
    assert stage_slots([0]) == [(0, -1)] and stage_slots([1, 2, 3, 4, 5]) == slot_inputs()
    assert stage_slots([0, 2]) is None
    case, cam = torch.tensor([1, 1, 2, 5]), torch.tensor([-1, 2, 0, 1])
    assert stage_slot([1, 2, 3, 4, 5], case, cam).tolist() == teacher_slot(case, cam).tolist() == [0, 3, 4, 7]
    assert slot_inputs()[4] == (2, -1) and slot_inputs()[3] == (1, 2)
    assert stage_slot([0], torch.zeros(3, dtype=torch.long), torch.tensor([-1, 0, 2])).tolist() == [0, 0, 0]


def _dm(train: int, val: int, draws: int) -> SimpleNamespace:
    split = {"train": [0] * train, "val": [0] * val}  # a split's length: its frames
    return SimpleNamespace(train_sampler=lambda: [0] * draws, dataset=SimpleNamespace(split=split.__getitem__))


def test_a_split_is_cached_only_where_it_is_read_more_often_than_the_cache_computes() -> None:
    cpu = load_profile("cpu")
    dm = _dm(cpu.data.train, cpu.data.val, 7 * cpu.train.samples_per_bin)  # 24,000 / 600 frames, 3,500 draws
    splits = {st: frozen_cache_splits(load_stage(st), create_network(load_stage(st).network), dm, cpu.train.epochs,
                                      True) for st in ("s13", "s3", "s3_top2", "baseline", "mmen_e2e", "s11")}
    # s13: one variant, 16 x 3,500 draws > 24,000 frames; s3: 8 variants, 56,000 draws < 192,000
    assert splits == {"s13": ["train", "val"], "s3": ["val"], "s3_top2": ["val"], "baseline": [], "mmen_e2e": [],
                      "s11": []}
    assert frozen_cache_splits(load_stage("s13"), create_network("lidar_gating"), dm, 16, False) == []
    assert frozen_cache_splits(load_stage("s3"), create_network("mmen"), _dm(24000, 600, 3500), 1, True) == []
