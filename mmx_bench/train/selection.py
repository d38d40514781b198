"""Checkpoint choice for the fixed-window diagnosis: each window from its own best epoch.

The five window pairs (expert + head) of ``lidar_windows`` share no parameter, so they are five
networks trained side by side. One checkpoint on their summed validation loss would give all five
the same epoch, and a window's test MSE would then move with the others' luck on the validation
maps (docs/calibration.md: with twice the epochs, the summed loss picked epoch 22 instead of 9 and
the five windows' test MSEs moved by -0.0096 to +0.0041). ``WindowBest`` keeps each pair as it was
at the epoch of its own lowest validation MSE, as if each had been trained and chosen alone.
``chosen_window_metrics`` then names the best window as a user would pick it: on validation, not test.
"""

from __future__ import annotations

import math

import lightning as L
import numpy as np
import torch
from torch import nn

from mmx_bench.sensors import WINDOW_NAMES


def window_metric(name: str) -> str:
    """The validation metric of one fixed window, logged by ``StageModule`` each epoch."""
    return f"val_mse_window_{name}"


def chosen_window_metrics(val: list[float], test: dict[str, float]) -> dict[str, float]:
    """Each window's validation MSE at its chosen epoch (``val``, in ``WINDOW_NAMES`` order), and as
    ``test_mse_window_chosen`` the test MSE of the window whose validation MSE is lowest (``test`` holds
    each window's ``test_mse_window_<name>``). The lowest of the five test MSEs would pick on test."""
    out = {window_metric(name): float(v) for name, v in zip(WINDOW_NAMES, val, strict=True)}
    out["test_mse_window_chosen"] = test[f"test_mse_window_{WINDOW_NAMES[int(np.argmin(val))]}"]
    return out


def _window_state(net: nn.Module, j: int) -> dict[str, torch.Tensor]:
    """Window j's own parameters and buffers (its expert and head), copied to the CPU."""
    parts = {"experts": net.experts[j], "heads": net.heads[j]}
    return {f"{p}.{j}.{k}": v.detach().cpu().clone() for p, m in parts.items() for k, v in m.state_dict().items()}


class WindowBest(L.Callback):
    """After each validation, keep a copy of every window whose validation MSE is its lowest so far.

    Its state (scores and copies) goes into Lightning's checkpoints, so a killed stage resumes with it.
    Lightning runs checkpoint callbacks after the others, so ``last.ckpt`` holds this epoch's update.
    """

    def __init__(self) -> None:
        self.scores = [math.inf] * len(WINDOW_NAMES)
        self.states: list[dict[str, torch.Tensor] | None] = [None] * len(WINDOW_NAMES)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        for j, name in enumerate(WINDOW_NAMES):
            v = float(trainer.callback_metrics[window_metric(name)])
            if v < self.scores[j]:
                self.scores[j], self.states[j] = v, _window_state(pl_module.net, j)

    def state_dict(self) -> dict:
        return {"scores": list(self.scores), "states": list(self.states)}

    def load_state_dict(self, state_dict: dict) -> None:
        self.scores, self.states = list(state_dict["scores"]), list(state_dict["states"])

    def apply(self, net: nn.Module) -> float:
        """Load every window's best copy into ``net``; the sum of their validation MSEs (what the summed
        loss of these epochs would be)."""
        if any(s is None for s in self.states):
            raise RuntimeError("lidar_windows: a window has no validated epoch to choose")
        for state in self.states:
            unexpected = net.load_state_dict(state, strict=False).unexpected_keys
            if unexpected:
                raise RuntimeError(f"lidar_windows: the kept window copies hold unknown keys {unexpected[:3]}")
        return float(sum(self.scores))
