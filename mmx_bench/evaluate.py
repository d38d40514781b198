"""One evaluation loop for every network, gate and failure case.

Inputs are masked with :func:`mmx_bench.sensors.apply_failure`; case 1's camera draw comes
from :func:`mmx_bench.sensors.eval_camera_choice`, so every network and every seed sees
the same test inputs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch

from mmx_bench.sensors import SENSOR_NAMES, WINDOW_NAMES, apply_failure, eval_camera_choice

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


def window_metrics(pred: dict[str, np.ndarray]) -> dict[str, float]:
    """The fixed-window diagnosis from ``window_steer [N, 5]``: each window's test MSE, overall and per
    steering bin, the best window, the mean of the five, and the rule that crops toward the turn
    (the rightmost window when the true steer > 0.33, the leftmost when < -0.33, else the centre;
    it reads the label, so it bounds what a crop choice could give, it is not a method)."""
    from mmx_bench.data.bins import steer_bin

    ws, y = pred["window_steer"].astype(np.float64), pred["steer"].astype(np.float64)
    err = (ws - y[:, None]) ** 2
    per = err.mean(0)
    out = {f"test_mse_window_{name}": float(per[j]) for j, name in enumerate(WINDOW_NAMES)}
    out["test_mse_window_best"] = float(per.min())
    out["test_mse_window_mean5"] = float(np.mean((ws.mean(1) - y) ** 2))
    rule = np.where(y > 0.33, len(WINDOW_NAMES) - 1, np.where(y < -0.33, 0, len(WINDOW_NAMES) // 2))
    out["test_mse_window_rule"] = float(err[np.arange(len(y)), rule].mean())
    b = steer_bin(y)
    for k in np.unique(b):
        for j, name in enumerate(WINDOW_NAMES):
            out[f"test_mse_window_{name}_bin{k}"] = float(err[b == k, j].mean())
    return out


def selection_fractions(route: np.ndarray) -> dict[str, float]:
    """Fraction of samples routed to each sensor, keyed left/center/right/lidar."""
    n = max(len(route), 1)
    return {name: float(np.sum(route == i) / n) for i, name in enumerate(SENSOR_NAMES)}


def gate_probabilities(pred: dict[str, np.ndarray]) -> np.ndarray | None:
    """Per-sample gate values ``[N, k]``: a soft gate's ``gate``, else the softmax of ``gate_logits``."""
    if "gate" in pred:
        return pred["gate"].astype(np.float64)
    if "gate_logits" not in pred:
        return None
    z = pred["gate_logits"].astype(np.float64)
    e = np.exp(z - z.max(1, keepdims=True))
    return e / e.sum(1, keepdims=True)


def expert_names(k: int) -> tuple[str, ...]:
    """Names of a k-way gate's experts: step 1.1's five windows or the four sensors."""
    return {len(WINDOW_NAMES): WINDOW_NAMES, len(SENSOR_NAMES): SENSOR_NAMES}.get(k, tuple(map(str, range(k))))


def gate_stats(g: np.ndarray) -> dict[str, float]:
    """What Fig. 8 shows of a gate ``g [N, k]``: its confidence and which experts it uses.

    ``gate_max``: mean over samples of the largest gate value (1 = one-hot, 1/k = uniform);
    ``gate_entropy``: mean per-sample entropy in nats (0 = one-hot, log k = uniform);
    ``usage_<expert>``: fraction of samples whose largest gate value is that expert's.
    """
    g = np.clip(g, 1e-12, 1.0)
    top = g.argmax(1)
    out = {"gate_max": float(g.max(1).mean()), "gate_entropy": float(-(g * np.log(g)).sum(1).mean())}
    for j, name in enumerate(expert_names(g.shape[1])):
        out[f"usage_{name}"] = float(np.mean(top == j))
    return out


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
