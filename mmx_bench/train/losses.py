"""The paper's losses (section III-B, IV-C), as plain functions of tensors."""

from __future__ import annotations

import torch
import torch.nn.functional as F

_EPS = 1e-12  # keeps log(0) finite when a gate output underflows


def sparsity_loss(g: torch.Tensor) -> torch.Tensor:
    """L_sparsity = sum_i -g_i log g_i, averaged over the batch: rewards confident gates."""
    return -(g * (g + _EPS).log()).sum(-1).mean()


def nentropy_loss(g: torch.Tensor) -> torch.Tensor:
    """L_nentropy = sum_i p_i log p_i with p the batch mean of g: penalises a collapsed gate."""
    p = g.mean(0)
    return (p * (p + _EPS).log()).sum()


def gated_loss(pred: torch.Tensor, y: torch.Tensor, g: torch.Tensor, alpha: float, beta: float) -> torch.Tensor:
    """L = mean (y - y_hat)^2 + alpha L_sparsity + beta L_nentropy (steps 1.1 and 2.1)."""
    return F.mse_loss(pred, y) + alpha * sparsity_loss(g) + beta * nentropy_loss(g)


def kd_loss(student_logits: torch.Tensor, teacher_logits: torch.Tensor, temperature: float) -> torch.Tensor:
    """Hinton et al.: T^2 KL(softmax(teacher / T) || softmax(student / T)), batch mean."""
    t = temperature
    return (t * t) * F.kl_div(
        F.log_softmax(student_logits / t, -1), F.softmax(teacher_logits / t, -1), reduction="batchmean"
    )


def distill_loss(
    student_logits: torch.Tensor, teacher_logits: torch.Tensor, student_term: torch.Tensor, temperature: float,
    kd_weight: float,
) -> torch.Tensor:
    """kd_weight x distillation + (1 - kd_weight) x the student loss (0.9 / 0.1 in the paper)."""
    return kd_weight * kd_loss(student_logits, teacher_logits, temperature) + (1 - kd_weight) * student_term


def sensor_dropout_loss(
    pred_subset: torch.Tensor, pred_full: torch.Tensor, y: torch.Tensor, lam: float
) -> torch.Tensor:
    """Liu et al.: MSE of the dropped-subset prediction + lambda ||y_subset - stopgrad(y_full)||^2."""
    return F.mse_loss(pred_subset, y) + lam * F.mse_loss(pred_subset, pred_full.detach())


def window_errors(window_pred: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Each fixed window's squared error per sample, ``[B, k]`` (``window_pred`` is ``[B, k]``)."""
    return (window_pred - y[:, None]) ** 2


def windows_loss(window_pred: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The fixed-window diagnosis: the sum over windows of each window's MSE."""
    return window_errors(window_pred, y).mean(0).sum()


def regression_loss(out: dict[str, torch.Tensor], y: torch.Tensor, alpha: float, beta: float, sd_lambda: float,
                    train: bool) -> torch.Tensor:
    """The ``regress`` objective, chosen by what the network's outputs hold: each fixed window's own
    error (diagnosis), Sensor Dropout's subset loss, the gated loss of steps 1.1 / 2.1 (training only:
    validation, like the test, scores the steering alone), else the steering MSE."""
    if "window_steer" in out:
        return windows_loss(out["window_steer"], y)
    if train and "steer_full" in out:
        return sensor_dropout_loss(out["steer"], out["steer_full"], y, sd_lambda)
    if train and "gate" in out:
        return gated_loss(out["steer"], y, out["gate"], alpha, beta)
    return F.mse_loss(out["steer"], y)
