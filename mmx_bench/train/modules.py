"""The LightningModule that trains every stage, apart from the plain networks it trains.

One module, three objectives (docs/design.md section 5):

- ``regress``: steering MSE, plus the sparsity / negative-entropy terms for gated networks
  (s11, s21) and Sensor Dropout's subset dropout with its auxiliary loss;
- ``distill_lidar_gate`` (s12): G^L learns the s11 gate, KD + MSE on g_L;
- ``distill_main_gate`` (s22): G^M learns the five s21 gates, KD + CE on their argmax.

Failure masks come from :mod:`mmx_bench.sensors` and the batch's sample index: training
draws depend on (seed, epoch, index), validation draws on (dataset, split, index).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import lightning as L
import torch
import torch.nn.functional as F
from torch import nn

from mmx_bench.config import StageConfig
from mmx_bench.nets.gates import window_gate_value
from mmx_bench.sensors import WINDOW_NAMES, apply_failure, eval_camera_choice, keyed_uniform_int, train_draws
from mmx_bench.train import losses
from mmx_bench.train.runtime import channels_last_inputs
from mmx_bench.train.selection import window_metric


# Cached outputs of a stage on cases 1-5 (the main-gate distillation's teachers) are held
# per sample in 8 slots: case 1 with each of its 4 camera draws (none, left, center, right), then cases 2..5.
def teacher_slot(case: torch.Tensor, cam_choice: torch.Tensor) -> torch.Tensor:
    return torch.where(case == 1, cam_choice + 1, case + 2)


def slot_inputs() -> list[tuple[int, int]]:
    """(case, camera draw) of each slot, in slot order."""
    return [(1, c) for c in (-1, 0, 1, 2)] + [(c, -1) for c in (2, 3, 4, 5)]


def stage_slots(cases: list[int]) -> list[tuple[int, int]] | None:
    """The input variants a stage on ``cases`` trains and validates on: clean inputs alone, or the 8 slots of
    cases 1-5; None for a mix of clean and failed inputs (no stage has one)."""
    if cases == [0]:
        return [(0, -1)]
    return slot_inputs() if 0 not in cases else None


def stage_slot(cases: list[int], case: torch.Tensor, cam_choice: torch.Tensor) -> torch.Tensor:
    """Each sample's slot of ``stage_slots(cases)``."""
    return torch.zeros_like(case) if cases == [0] else teacher_slot(case, cam_choice)


def cached(table: torch.Tensor, index: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
    """The rows of a teacher cache (``[N, slots, k]``, train/caches.py) for these samples and slots; a pair
    the cache did not plan for (NaN) is an error, not a silent zero."""
    rows = table[index, slot]
    if torch.isnan(rows).any():
        bad = index[torch.isnan(rows).any(1)][:4].tolist()
        raise RuntimeError(f"the teacher cache has no entry for samples {bad}: the stage read a (sample, input "
                           "variant) pair its cache was not computed for; delete the stage's cache/ folder")
    return rows


def freeze(net: nn.Module, prefixes: list[str]) -> list[nn.Module]:
    """No gradient and eval mode (BatchNorm's running statistics) for the modules under ``prefixes``."""
    mods = [net.get_submodule(p) if p else net for p in prefixes]
    for m in mods:
        m.requires_grad_(False)
        m.eval()
    return mods


def batchnorms(net: nn.Module, prefixes: list[str]) -> list[nn.Module]:
    """The BatchNorm layers under ``prefixes``: kept in eval mode, so they normalise with the running statistics
    their earlier stage left (``frozen_bn``) while their scale and shift, and the layers around them, train."""
    return [m for p in prefixes for m in (net.get_submodule(p) if p else net).modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def lr_factor(cfg: StageConfig, steps: int, epochs: int) -> Callable[[int], float]:
    """The learning rate at optimizer step ``s``, as a fraction of ``cfg.lr``: a linear warm-up over the first
    ``cfg.lr_warmup_epochs`` epochs (Adam's first steps, unwarmed, threw a seed into a plateau:
    docs/calibration.md), then constant or a cosine decay to 0 at the stage's last step."""
    warm = cfg.lr_warmup_epochs * steps / epochs

    def factor(s: int) -> float:
        f = min(1.0, (s + 1) / warm) if warm > 0 else 1.0
        return f * 0.5 * (1.0 + math.cos(math.pi * s / steps)) if cfg.lr_schedule == "cosine" else f

    return factor


class StageModule(L.LightningModule):
    def __init__(
        self,
        net: nn.Module,
        cfg: StageConfig,
        seed: int,
        fingerprint: str,
        teacher_logits: dict[str, torch.Tensor] | None = None,  # split -> the teachers' cached logits [N, slots, k]
        channels_last: bool = False,
    ) -> None:
        super().__init__()
        self.net, self.cfg, self.seed, self.fingerprint = net, cfg, seed, fingerprint
        self.frozen = freeze(net, cfg.frozen) + batchnorms(net, cfg.frozen_bn)  # all kept in eval mode
        self.teacher_logits = teacher_logits or {}
        self.channels_last = channels_last
        if channels_last:
            self.net.to(memory_format=torch.channels_last)
        self._val: list[tuple[float, int]] = []
        self._val_windows: list[torch.Tensor] = []  # the fixed-window diagnosis: each window's squared errors

    # Frozen parts (and frozen_bn's BatchNorm layers) stay in eval mode whatever Lightning does to the module's mode:
    # a whole-module train() and the start of every training epoch both put them back.
    def train(self, mode: bool = True) -> StageModule:
        super().train(mode)
        for m in self.frozen:
            m.eval()
        return self

    def on_fit_start(self) -> None:
        self.teacher_logits = {s: t.to(self.device) for s, t in self.teacher_logits.items()}  # once, not every step

    def on_train_epoch_start(self) -> None:
        for m in self.frozen:
            m.eval()

    def configure_optimizers(self) -> torch.optim.Optimizer | dict:
        params = [p for p in self.net.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=self.cfg.lr)
        if self.cfg.lr_schedule == "constant" and self.cfg.lr_warmup_epochs == 0:
            return opt
        steps = max(int(self.trainer.estimated_stepping_batches), 1)
        factor = lr_factor(self.cfg, steps, max(int(self.trainer.max_epochs or 1), 1))
        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # --- one objective, used by training and validation alike -------------------------
    def objective(
        self, batch: dict[str, torch.Tensor], case: torch.Tensor, cam: torch.Tensor, split: str, train: bool
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cams, lidar = apply_failure(batch["cams"], batch["lidar"], case, cam)
        if self.channels_last:
            cams, lidar = channels_last_inputs(cams, lidar)
        cfg = self.cfg
        if cfg.objective == "regress":
            if train:
                out = self.net.forward_train(cams, lidar, self._step_generator(), cfg.gate_relaxation)
            else:
                out = self.net.forward_aux(cams, lidar)
            return losses.regression_loss(out, batch["steer"], cfg.alpha, cfg.beta, cfg.sd_lambda, train), out
        out = self.net.forward_aux(cams, lidar)
        return self._distill(out, batch, case, cam, split), out

    def _step_generator(self) -> torch.Generator:
        """The training step's own random stream (Sensor Dropout's subsets): a pure function of (seed, step).
        Keyed "sd" since Sensor Dropout was its first user; the key fixes the committed numbers."""
        step_seed = keyed_uniform_int(("sd", self.seed), [self.global_step], 2**62)[0]
        return torch.Generator().manual_seed(int(step_seed))

    def _distill(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], case: torch.Tensor,
                 cam: torch.Tensor, split: str) -> torch.Tensor:
        """Steps 1.2 (G^L learns the s11 gate: KD + MSE on g_L) and 2.2 (G^M learns the five s21 gates: KD + CE
        on their argmax), against the teachers' cached logits."""
        cfg = self.cfg
        t_logits = cached(self.teacher_logits[split], batch["index"], stage_slot(cfg.cases, case, cam))
        if cfg.objective == "distill_lidar_gate":
            student = F.mse_loss(out["g_l"], window_gate_value(t_logits))
        else:
            student = F.cross_entropy(out["gate_logits"], t_logits.argmax(-1))
        return losses.distill_loss(out["gate_logits"], t_logits, student, cfg.kd_temperature, cfg.kd_weight)

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        case, cam = train_draws(self.seed, self.current_epoch, batch["index"], self.cfg.cases)
        loss, _ = self.objective(batch, case.to(self.device), cam.to(self.device), "train", train=True)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite training loss at epoch {self.current_epoch}, step {self.global_step} "
                                     f"(batch indices {batch['index'][:8].tolist()}...): check the data with "
                                     "`mmx-bench data validate`")
        self.log("train_loss", loss, prog_bar=True, on_step=True, on_epoch=True, sync_dist=True,
                 batch_size=batch["steer"].shape[0])
        return loss

    def on_validation_epoch_start(self) -> None:
        self._val, self._val_windows = [], []

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        idx = batch["index"]
        cam = eval_camera_choice(self.fingerprint, "val", idx).to(self.device)
        for c in self.cfg.cases:  # the mean over the cases the stage trains on
            loss, out = self.objective(batch, torch.full_like(idx, c), cam, "val", train=False)
            self._val.append((float(loss) * idx.shape[0], idx.shape[0]))
            if "window_steer" in out:
                self._val_windows.append(losses.window_errors(out["window_steer"].float(), batch["steer"]).detach())

    def on_validation_epoch_end(self) -> None:
        total = sum(n for _, n in self._val)
        val = torch.tensor(sum(s for s, _ in self._val) / max(total, 1), device=self.device)
        self.log("val_loss", val, prog_bar=True, sync_dist=True)
        if self.cfg.objective == "regress":
            self.log("val_mse", val, sync_dist=True)
        if self._val_windows:  # each window's own val MSE: selection.WindowBest chooses each window's epoch by it
            per = torch.cat(self._val_windows).mean(0)
            for name, v in zip(WINDOW_NAMES, per, strict=True):
                self.log(window_metric(name), v, sync_dist=True)
