"""One evaluation loop for every network, gate and failure case.

Inputs are masked with :func:`mmx_bench.sensors.apply_failure`; case 1's camera draw comes
from :func:`mmx_bench.sensors.eval_camera_choice`, so every network and every seed sees
the same test inputs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch

from mmx_bench.sensors import SENSOR_NAMES, apply_failure, eval_camera_choice

Outputs = dict[str, torch.Tensor]


@torch.inference_mode()
def predict(
    fn: Callable[[torch.Tensor, torch.Tensor], Outputs],
    loader: Iterable[dict[str, torch.Tensor]],
    case: int,
    fingerprint: str,
    split: str,
    device: torch.device | str = "cpu",
) -> dict[str, np.ndarray]:
    """Run ``fn(cams, lidar) -> outputs`` over ``loader`` under failure ``case``.

    Returns per-sample arrays: ``index``, ``case``, ``cam_off`` (case 1's disabled camera,
    -1 for none), ``steer`` (the truth) and every output of ``fn``.
    """
    cols: dict[str, list[np.ndarray]] = {}

    def add(k: str, v: torch.Tensor) -> None:
        cols.setdefault(k, []).append(v.detach().float().cpu().numpy() if v.is_floating_point() else v.cpu().numpy())

    for batch in loader:
        idx = batch["index"]
        cam = eval_camera_choice(fingerprint, split, idx)
        case_t = torch.full_like(idx, case)
        cams, lidar = apply_failure(batch["cams"].to(device), batch["lidar"].to(device), case_t, cam)
        out = fn(cams, lidar)
        add("index", idx)
        add("case", case_t)
        add("cam_off", torch.where(case_t == 1, cam, torch.full_like(cam, -1)))
        add("steer", batch["steer"])
        for k, v in out.items():
            if k == "steer":
                add("pred", v)
            elif k != "steer_full":
                add(k, v)
    return {k: np.concatenate(v) for k, v in cols.items()}


def mse(pred: dict[str, np.ndarray]) -> float:
    return float(np.mean((pred["pred"].astype(np.float64) - pred["steer"]) ** 2))


def selection_fractions(route: np.ndarray) -> dict[str, float]:
    """Fraction of samples routed to each sensor, keyed left/center/right/lidar."""
    n = max(len(route), 1)
    return {name: float(np.sum(route == i) / n) for i, name in enumerate(SENSOR_NAMES)}


def flatten_for_csv(pred: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Split 2-D outputs (gates, logits) into one column per entry: gate_0, gate_1, ..."""
    out = {}
    for k, v in pred.items():
        if v.ndim == 1:
            out[k] = v
        else:
            for j in range(v.shape[1]):
                out[f"{k}_{j}"] = v[:, j]
    return out
