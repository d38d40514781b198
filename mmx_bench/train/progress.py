"""Progress lines for long runs: one per epoch, with the stage's ETA."""

from __future__ import annotations

import time
from pathlib import Path

import lightning as L

from mmx_bench.io import atomic_write_text, fmt_s


class StageClock:
    """A stage's wall time over all its attempts. A killed stage resumes from its last epoch's checkpoint, so
    the time up to that epoch (kept in ``<work>/elapsed_s`` at each epoch's end) counts, and this attempt's
    time adds to it: the ``wall_time_s`` of a resumed stage is not just its last attempt's."""

    def __init__(self, work: Path, resumes: bool) -> None:
        """``resumes``: this attempt goes on from an earlier one's checkpoint (else it starts afresh)."""
        self.file = work / "elapsed_s"
        self.prior = 0.0
        if resumes:
            try:
                self.prior = float(self.file.read_text())
            except (OSError, ValueError):
                pass  # killed before its first epoch's end was recorded: that time is lost, not made up
        self.t0 = time.time()

    def elapsed(self) -> float:
        return self.prior + time.time() - self.t0

    def save(self) -> None:
        atomic_write_text(self.file, f"{self.elapsed():.1f}\n")


class EpochPrinter(L.Callback):
    """``[stage seed S] epoch e/E train_loss .. val_loss .. (elapsed, ETA)`` after each epoch; ``clock``
    (rank 0's) is saved then, beside the epoch's checkpoint."""

    def __init__(self, stage: str, seed: int, clock: StageClock | None = None) -> None:
        self.stage, self.seed, self.t0, self.clock = stage, seed, 0.0, clock

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.t0, self.start_epoch = time.time(), trainer.current_epoch

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        if self.clock is not None:
            self.clock.save()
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
