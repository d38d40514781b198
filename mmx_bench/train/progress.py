"""Progress lines for long runs: one per epoch, with the stage's ETA."""

from __future__ import annotations

import time

import lightning as L

from mmx_bench.io import fmt_s


class EpochPrinter(L.Callback):
    """``[stage seed S] epoch e/E train_loss .. val_loss .. (elapsed, ETA)`` after each epoch."""

    def __init__(self, stage: str, seed: int) -> None:
        self.stage, self.seed, self.t0 = stage, seed, 0.0

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.t0, self.start_epoch = time.time(), trainer.current_epoch

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        m = trainer.callback_metrics
        done = trainer.current_epoch + 1 - self.start_epoch
        elapsed = time.time() - self.t0
        eta = elapsed / max(done, 1) * (trainer.max_epochs - trainer.current_epoch - 1)
        parts = [f"{k} {float(m[k]):.4f}" for k in ("train_loss", "val_loss") if k in m]
        print(f"[{self.stage} seed {self.seed}] epoch {trainer.current_epoch + 1}/{trainer.max_epochs} "
              f"{' '.join(parts)} ({fmt_s(elapsed)} elapsed, ETA {fmt_s(eta)})", flush=True)


class FaultInjection(L.Callback):
    """For the reliability tests: ``MMX_FAULT=kill@N`` SIGKILLs the process, ``raise@N`` raises, at global step N.

    Only added to the Trainer when ``MMX_FAULT`` is set.
    """

    def __init__(self, spec: str) -> None:
        kind, _, step = spec.partition("@")
        if kind not in ("kill", "raise") or not step.isdigit():
            raise ValueError(f"MMX_FAULT={spec!r}: expected kill@STEP or raise@STEP")
        self.kind, self.step = kind, int(step)

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: object,
                             batch_idx: int) -> None:
        if trainer.global_step == self.step:
            if self.kind == "kill":
                import os
                import signal

                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"MMX_FAULT: injected failure at step {self.step}")
