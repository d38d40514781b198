"""Evaluation after training: the test metrics of docs/design.md section 6, the per-sample predictions
artifact and the FLOP counts of the trained network."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from mmx_bench import evaluate
from mmx_bench.config import StageConfig
from mmx_bench.io import atomic_write_text, csv_text
from mmx_bench.nets import network_spec
from mmx_bench.nets.gates import window_gate_value
from mmx_bench.sensors import FAILURE_CASES, LIDAR_INDEX
from mmx_bench.train.caches import scored_by_s21
from mmx_bench.train.runtime import Runtime, output_fn

if TYPE_CHECKING:
    from mmx_bench.data.module import DriveDataModule


def evaluate_stage(
    cfg: StageConfig, net: nn.Module, dm: DriveDataModule, fingerprint: str, out_dir: Path, rt: Runtime, teachers: dict,
) -> tuple[dict[str, float], list[Path]]:
    """Test metrics of docs/design.md section 6 and the per-sample predictions artifact."""
    fn = output_fn(net, rt)
    metrics: dict[str, float] = {}
    tables = []
    cases = eval_cases(cfg)
    loader = dm.test_dataloader()

    def teacher(name: str, case: int) -> dict[str, np.ndarray]:
        return evaluate.predict(teachers[name], loader, case, fingerprint, "test", rt.device)

    for case in cases:
        pred = evaluate.predict(fn, loader, case, fingerprint, "test", rt.device)
        if "pred" in pred:
            metrics[f"test_mse_case{case}"] = evaluate.mse(pred)
        if "nonfinite" in pred and case == cases[0]:  # read as "no return" (docs/design.md section 8c)
            metrics["test_nonfinite_values"] = float(pred["nonfinite"].sum())
        metrics |= _teacher_metrics(cfg, pred, case, teacher)
        metrics |= _case_metrics(pred, case)
        tables.append(evaluate.flatten_for_csv(pred))
    if all(f"test_mse_case{c}" in metrics for c in FAILURE_CASES):
        metrics["test_mse_avg"] = float(np.mean([metrics[f"test_mse_case{c}"] for c in FAILURE_CASES]))
    pred_path = out_dir / "predictions_test.csv"
    atomic_write_text(pred_path, predictions_csv(tables))
    return metrics, [pred_path]


def eval_cases(cfg: StageConfig) -> list[int]:
    """The failure cases a stage's network is tested on."""
    spec = network_spec(cfg.network)
    if spec.gate:  # G^L is tested where it learned (case 0); G^M on the failures it routes around
        return list(FAILURE_CASES) if spec.multimodal else [0]
    if spec.stage == "s21":
        # A stage-2.1 network only ever saw its own case: elsewhere (say LiDAR on, for the one
        # trained with LiDAR off) its BatchNorm statistics make the outputs meaningless.
        return list(cfg.cases)
    return [0, *FAILURE_CASES] if spec.multimodal else [0]


def _teacher_metrics(cfg: StageConfig, pred: dict[str, np.ndarray], case: int,
                     teacher: Callable[[str, int], dict[str, np.ndarray]]) -> dict[str, float]:
    """Agreement with the teachers: the main gate's accuracy against the step-2.1 gates (Table I), and
    G^L's distillation of the step-1.1 gate. Adds the teachers' choices to ``pred`` (the artifact)."""
    out = {}
    if scored_by_s21(cfg) and case in FAILURE_CASES:
        pred.setdefault("route", pred["gate_logits"].argmax(1))
        pred["teacher_route"] = teacher(f"s21_case{case}", case)["gate_logits"].argmax(1)
        out[f"gate_acc_case{case}"] = float(100 * np.mean(pred["route"] == pred["teacher_route"]))
    if cfg.objective == "distill_lidar_gate":
        t = teacher(cfg.needs[0], 0)
        t_gl = window_gate_value(torch.from_numpy(t["gate_logits"])).numpy()
        pred["teacher_g_l"] = t_gl
        out["test_gl_mse"] = float(np.mean((pred["g_l"] - t_gl) ** 2))
        out["test_window_acc"] = float(100 * np.mean(pred["gate_logits"].argmax(1) == t["gate"].argmax(1)))
    return out


def _case_metrics(pred: dict[str, np.ndarray], case: int) -> dict[str, float]:
    """What the outputs say beyond the MSE: routes chosen, fixed-window errors, the gate's confidence."""
    out = {}
    if "route" in pred and case != 0:
        for name, frac in evaluate.selection_fractions(pred["route"]).items():
            out[f"select_case{case}_{name}"] = frac
    if "route2" in pred and case != 0:  # top-2: the share whose pair includes LiDAR (its FLOPs)
        out[f"pair_case{case}_lidar"] = float(np.mean((pred["route"] == LIDAR_INDEX) | (pred["route2"] == LIDAR_INDEX)))
    if "window_steer" in pred:
        out |= evaluate.window_metrics(pred)
    g = evaluate.gate_probabilities(pred)
    if g is not None:  # the gate's confidence and expert usage (Fig. 8)
        out |= {_per_case(k, case): v for k, v in evaluate.gate_stats(g).items()}
    return out


def predictions_csv(tables: list[dict[str, np.ndarray]]) -> str:
    """Per-sample tables (one per case, flattened) as one CSV; a column a table lacks is empty there."""
    cols = list(dict.fromkeys(k for t in tables for k in t))
    rows = []
    for t in tables:
        n = len(t["index"])
        arrs = [t.get(c, np.full(n, np.nan)) for c in cols]
        rows += [[a[i] for a in arrs] for i in range(n)]
    return csv_text(cols, rows)


def _per_case(key: str, case: int) -> str:
    """gate_max -> gate_max_case2; usage_lidar -> usage_case2_lidar (named like select_case2_lidar)."""
    if key.startswith("usage_"):
        return f"usage_case{case}_{key.removeprefix('usage_')}"
    return f"{key}_case{case}"


def flop_metrics(cfg: StageConfig, net: nn.Module, metrics: dict[str, float]) -> dict[str, float]:
    """flops_fvcore, flops_paper and params of the trained network (MMEN: weighted by its test routes)."""
    from mmx_bench import flops

    spec = network_spec(cfg.network)
    if spec.gate:
        return {"params": float(sum(p.numel() for p in net.parameters()))}
    rows = spec.rows
    if not rows:
        fc = flops.count_flops(net)
        return {"flops_fvcore": fc.fvcore, "flops_paper": fc.paper, "params": float(fc.params)}
    counts = {r.id: flops.count_flops(flops.row_module(r, spec)) for r in rows}
    out = {"params": float(sum(p.numel() for p in net.parameters()))}
    if len(rows) == 1:
        fc = counts[rows[0].id]
        return out | {"flops_fvcore": fc.fvcore, "flops_paper": fc.paper}
    # MMEN: each route's count, and the mean over the routes it took on the test cases 1-5 (top-2: the pairs).
    lidar_row, other = sorted(rows, key=lambda r: not r.key.startswith("lidar"))  # the route (pair) with LiDAR first
    share = "pair_case{}_lidar" if lidar_row.key == "lidar_camera" else "select_case{}_lidar"
    lidar_share = np.mean([metrics.get(share.format(c), 0.0) for c in FAILURE_CASES])
    for r in rows:
        out[f"flops_paper_{r.key}"] = counts[r.id].paper
        out[f"flops_fvcore_{r.key}"] = counts[r.id].fvcore
    for kind in ("paper", "fvcore"):
        lid, rest = getattr(counts[lidar_row.id], kind), getattr(counts[other.id], kind)
        out[f"flops_{kind}"] = float(lidar_share * lid + (1 - lidar_share) * rest)
    return out
