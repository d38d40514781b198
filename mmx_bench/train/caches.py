"""Teachers and their caches: the output functions of the stages a stage needs, and the teacher logits of
the distillation stages (s12, s22).

A cache holds what the stage will read and nothing else: the (sample, input variant) pairs of every
epoch's training draws, and each validation sample in each of the stage's cases. Those are pure
functions of the seed, the epochs and the dataset, so they are known before training starts. Pairs the
stage never reads stay NaN, and reading one is an error (``modules.cached``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from mmx_bench.config import StageConfig
from mmx_bench.data.batches import balanced_indices, batch_loader
from mmx_bench.io import atomic_torch_save, short_digest
from mmx_bench.sensors import FAILURE_CASES, apply_failure, eval_camera_choice, train_draws
from mmx_bench.train.checkpoints import StagePaths, load_stage_net
from mmx_bench.train.modules import stage_slot, stage_slots
from mmx_bench.train.runtime import Runtime, output_fn

if TYPE_CHECKING:
    from mmx_bench.data.module import DriveDataModule


def scored_by_s21(cfg: StageConfig) -> bool:
    """The five s21 networks score this stage's main gate (Table I's gate_acc): s22's and mmen_e2e's."""
    return all(f"s21_case{c}" in cfg.needs for c in FAILURE_CASES)


def load_teachers(cfg: StageConfig, paths: StagePaths, fingerprint: str, rt: Runtime) -> dict:
    """The output functions of the stages ``cfg.needs`` names that this stage runs: the distillation
    teachers, or the s21 networks that score a main gate; none for a plain regression stage."""
    if cfg.objective == "regress" and not scored_by_s21(cfg):
        return {}
    out = {}
    for n in cfg.needs:
        out[n] = output_fn(load_stage_net(n, paths, fingerprint), rt)
    return out


def read_pairs(cfg: StageConfig, dm: DriveDataModule, seed: int, epochs: int, split: str) -> torch.Tensor:
    """``[P, 2]`` (sample index, slot of ``modules.stage_slots``): every pair the stage reads from ``split``,
    each once. Training: each epoch's balanced draw with its cases and camera draws; validation: each
    sample in each of the stage's cases, case 1 with the sample's fixed camera."""
    reads = []  # (sample indices, their slots), per epoch or per case
    if split == "train":
        steer = dm.dataset.split("train").steer
        for epoch in range(epochs):
            i = torch.from_numpy(balanced_indices(steer, dm.samples_per_bin, seed, epoch))
            reads.append((i, stage_slot(cfg.cases, *train_draws(seed, epoch, i, cfg.cases))))
    else:
        i = torch.arange(len(dm.dataset.split(split)))
        cam = eval_camera_choice(dm.fingerprint, split, i)
        reads += [(i, stage_slot(cfg.cases, torch.full_like(i, c), cam)) for c in cfg.cases]
    return torch.unique(torch.cat([torch.stack(r, 1) for r in reads]), dim=0)


def _path(cfg: StageConfig, paths: StagePaths, dm, split: str, name: str, pairs: torch.Tensor) -> Path:
    """A cache's file, keyed by the dataset, the split, the pairs it holds and the bytes of every checkpoint the
    stage reads or starts from."""
    sources = sorted(set(cfg.needs) | {src.split(":", 1)[0] for src in cfg.init.values()})
    key = short_digest([dm.fingerprint, split, hashlib.sha256(pairs.numpy().tobytes()).hexdigest(),
                        [hashlib.sha256(paths.final(n).read_bytes()).hexdigest() for n in sources]])
    return paths.cache(f"{name}-{split}-{key}")


def _compute(dm, split: str, rt: Runtime, pairs: torch.Tensor, slots: list[tuple[int, int]],
             fn: Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``fn(slot, cams, lidar)`` on each pair's sample under its slot's failure case: ``[N, slots, ...]``,
    NaN where no pair is."""
    n = len(dm.dataset.split(split))
    out: torch.Tensor | None = None
    with torch.inference_mode():
        for j, (case, cam) in enumerate(slots):
            wanted = pairs[pairs[:, 1] == j, 0].tolist()  # an empty sampler: no batch
            for batch in batch_loader(dm.data(split), dm.eval_batch_size, wanted):
                idx = batch["index"]
                cams, lidar = apply_failure(batch["cams"].to(rt.device), batch["lidar"].to(rt.device),
                                            torch.full_like(idx, case), torch.full_like(idx, cam))
                v = fn(j, cams, lidar)
                if out is None:
                    out = torch.full((n, len(slots), *v.shape[1:]), float("nan"))
                out[idx, j] = v.float().cpu()
    if out is None:
        raise RuntimeError(f"no (sample, input variant) pair of {split} to cache")
    return out



def teacher_cache(cfg: StageConfig, paths: StagePaths, dm: DriveDataModule, split: str, rt: Runtime, teachers: dict,
                  seed: int, epochs: int) -> torch.Tensor:
    """Teacher logits ``[N, slots, k]`` of the pairs the stage reads from ``split``.

    s12: the s11 gate on clean inputs (1 slot). s22: each case's s21 teacher on that case's
    inputs, case 1 with each of its four camera draws (8 slots, see ``modules.slot_inputs``).
    """
    names = cfg.needs
    pairs = read_pairs(cfg, dm, seed, epochs, split)
    path = _path(cfg, paths, dm, split, names[0] if len(names) == 1 else "s21", pairs)
    if path.is_file():
        return torch.load(path, weights_only=True)
    slots = stage_slots(cfg.cases)
    assert slots is not None
    slot_teacher = [teachers[names[0]] if cfg.objective == "distill_lidar_gate" else teachers[f"s21_case{c}"]
                    for c, _ in slots]
    print(f"[{cfg.network}] caching teacher outputs on {split}: {len(pairs)} (sample, input variant) pairs",
          flush=True)
    out = _compute(dm, split, rt, pairs, slots, lambda j, cams, lidar: slot_teacher[j](cams, lidar)["gate_logits"])
    atomic_torch_save(path, out)
    return out
