"""Teachers and their caches: the output functions of the stages a stage needs, the teacher logits of the
distillation stages (s12, s22), and the outputs of a stage's frozen parts (s13's G^L, s3's two gates), each
computed once per dataset and checkpoint."""

from __future__ import annotations

import hashlib
import io
import json

import torch

from mmx_bench.config import StageConfig
from mmx_bench.data.batches import batch_loader
from mmx_bench.io import atomic_write_bytes
from mmx_bench.sensors import FAILURE_CASES, apply_failure
from mmx_bench.train.checkpoints import StagePaths, load_stage_net
from mmx_bench.train.modules import N_TEACHER_SLOTS, slot_inputs, stage_slots
from mmx_bench.train.runtime import Runtime, channels_last_inputs, output_fn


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


def teacher_cache(cfg: StageConfig, paths: StagePaths, dm, fingerprint: str, split: str, rt: Runtime,
                  teachers: dict) -> torch.Tensor:
    """Teacher logits for every sample of ``split``: ``[N, slots, k]``.

    s12: the s11 gate on clean inputs (1 slot). s22: each case's s21 teacher on that case's
    inputs, case 1 with all four camera draws (8 slots, see ``modules.slot_inputs``).
    """
    names = cfg.needs
    key = _key(fingerprint, split, paths, names)
    path = paths.cache(f"{'+'.join(names) if len(names) == 1 else 's21'}-{split}-{key}")
    if path.is_file():
        return torch.load(path, weights_only=True)
    if cfg.objective == "distill_lidar_gate":
        slots = [(0, -1, teachers[names[0]])]
    else:
        slots = [(c, cam, teachers[f"s21_case{c}"]) for c, cam in slot_inputs()]
        assert len(slots) == N_TEACHER_SLOTS
    print(f"[{cfg.network}] caching teacher outputs on {split}: {len(slots)} input variants", flush=True)
    n = len(dm.dataset.split(split))
    out = None
    with torch.inference_mode():
        for batch in batch_loader(dm.data(split), dm.eval_batch_size):
            idx = batch["index"]
            for j, (case, cam, t) in enumerate(slots):
                cams, lidar = apply_failure(batch["cams"].to(rt.device), batch["lidar"].to(rt.device),
                                            torch.full_like(idx, case), torch.full_like(idx, cam))
                logits = t(cams, lidar)["gate_logits"].cpu()
                if out is None:
                    out = torch.zeros(n, len(slots), logits.shape[1])
                out[idx, j] = logits.float()
    assert out is not None
    _save(path, out)
    return out


def _key(fingerprint: str, split: str, paths: StagePaths, needs: list[str]) -> str:
    """A cache's key: the dataset, the split and the bytes of every checkpoint it was computed from."""
    return hashlib.sha256(json.dumps([fingerprint, split, [
        hashlib.sha256(paths.final(n).read_bytes()).hexdigest() for n in needs]]).encode()).hexdigest()[:16]


def _save(path, obj: object) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def frozen_cache_splits(cfg: StageConfig, net: torch.nn.Module, dm, epochs: int, enabled: bool) -> list[str]:
    """The splits whose frozen-part outputs the stage reads from a cache.

    Only a stage that freezes every part the network can cache, and trains as the network runs (no
    relaxation) on clean inputs or on cases 1-5, has one; and only for a split it reads more often than the
    cache would compute (every sample in every input variant): validation reads its fixed samples in
    every epoch and case, so it gains; training draws fresh samples and variants, so on a large set (the
    cpu profile's s3: 16 x 3,500 draws against 24,000 x 8 variants) computing in the step is cheaper.
    """
    parts = getattr(net, "FROZEN_PARTS", ())
    slots = stage_slots(cfg.cases)
    if not (enabled and parts and set(parts) <= set(cfg.frozen) and cfg.objective == "regress"
            and cfg.gate_relaxation == "none" and slots is not None):
        return []
    reads = {"train": epochs * len(dm.train_sampler()), "val": epochs * len(dm.dataset.split("val")) * len(cfg.cases)}
    return [s for s, n in reads.items() if n > len(dm.dataset.split(s)) * len(slots)]


def frozen_cache(cfg: StageConfig, paths: StagePaths, dm, fingerprint: str, split: str, rt: Runtime,
                 net: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``net.frozen_parts`` on every sample of ``split`` and input variant of the stage:
    ``{name: [N, slots, ...]}``, slots as ``modules.stage_slots``. Computed as a step computes them (the
    stage's memory layout, the frozen parts in eval mode, on the device the stage trains on), in fp32, where
    a bf16 profile's step would run them in bf16."""
    slots = stage_slots(cfg.cases)
    assert slots is not None
    path = paths.cache(f"frozen-{cfg.network}-{split}-{_key(fingerprint, split, paths, cfg.needs)}")
    if path.is_file():
        return torch.load(path, weights_only=True)
    print(f"[{cfg.network}] caching its frozen parts' outputs on {split}: {len(slots)} input variants", flush=True)
    n = len(dm.dataset.split(split))
    out: dict[str, torch.Tensor] = {}
    net.to(rt.device)
    with torch.inference_mode():
        for batch in batch_loader(dm.data(split), dm.eval_batch_size):
            idx = batch["index"]
            for j, (case, cam) in enumerate(slots):
                cams, lidar = apply_failure(batch["cams"].to(rt.device), batch["lidar"].to(rt.device),
                                            torch.full_like(idx, case), torch.full_like(idx, cam))
                if rt.channels_last:
                    cams, lidar = channels_last_inputs(cams, lidar)
                for k, v in net.frozen_parts(cams, lidar).items():
                    out.setdefault(k, torch.zeros(n, len(slots), *v.shape[1:]))[idx, j] = v.float().cpu()
    net.cpu()
    _save(path, out)
    return out
