"""Teachers and their caches: the output functions of the stages a stage needs, and the teacher logits
of the distillation stages (s12, s22), computed once per dataset and teacher."""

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
from mmx_bench.train.modules import N_TEACHER_SLOTS, slot_inputs
from mmx_bench.train.runtime import Runtime, output_fn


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
    key = hashlib.sha256(json.dumps([fingerprint, split, [
        hashlib.sha256(paths.final(n).read_bytes()).hexdigest() for n in names]]).encode()).hexdigest()[:16]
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
    buf = io.BytesIO()
    torch.save(out, buf)
    atomic_write_bytes(path, buf.getvalue())
    return out
