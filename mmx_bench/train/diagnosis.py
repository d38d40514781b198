"""Evaluation-only stages of ``make diagnose``: what explains the trained networks' numbers.

Each reads finished stages' checkpoints (its ``needs``), evaluates on the test split with
the one evaluation loop, and records an MLflow run of kind ``diagnosis``:

- ``teacher_crop`` (diagnosis c): s13's LiDAR expert and head, cropping where the s11
  teacher's gate points instead of where its student G^L points. The gap between the two
  is what the distillation of step 1.2 costs; s12's own run logs its agreement with the
  teacher's window (``test_window_acc``).
- ``mmen_routes`` (diagnosis d, e): the trained MMEN with the route forced to each sensor,
  per failure case; the gate's regret against the best fixed route and against the best
  route per frame; in cases 3-5, how much of the LiDAR crop falls on the disabled columns.

The fixed windows (diagnosis a, b), step 3 at 1e-3 and step 3 with the camera experts' BatchNorm statistics kept
(diagnosis f, ``s3_lr``, ``s3_bn``) are trained stages.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from mmx_bench import evaluate, tracking
from mmx_bench.config import profile_tag
from mmx_bench.io import atomic_write_text
from mmx_bench.nets import SteeringNet
from mmx_bench.nets.experts import MMEN, LidarGating, LidarWindowExperts
from mmx_bench.nets.fusion import N_SENSORS
from mmx_bench.nets.gates import window_gate_value
from mmx_bench.sensors import (
    FAILURE_CASES,
    LIDAR_INDEX,
    PARTIAL_LIDAR_CASES,
    SENSOR_NAMES,
    WINDOW,
    crop_lidar,
    crop_start,
    lidar_off_columns,
)
from mmx_bench.train.preflight import StageRequest


class TeacherCropped(SteeringNet):
    """s13's expert and head on the crop of the s11 teacher's g_L (``steer``) and of G^L's (``steer_student``)."""

    def __init__(self, s13: LidarGating, s11: LidarWindowExperts) -> None:
        super().__init__()
        self.s13, self.s11 = s13, s11

    def _head(self, lidar: torch.Tensor, g_l: torch.Tensor) -> torch.Tensor:
        v = self.s13.lidar_expert(crop_lidar(lidar, g_l))
        return self.s13.head(torch.cat([v, g_l[:, None].to(v.dtype)], 1))

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        lidar = lidar.float()
        _, g_student = self.s13.lidar_gate(lidar)
        g_teacher = window_gate_value(self.s11.forward_aux(cams, lidar)["gate_logits"].float())
        return {"steer": self._head(lidar, g_teacher), "steer_student": self._head(lidar, g_student),
                "g_l": g_student, "g_l_teacher": g_teacher}


class ForcedRoutes(SteeringNet):
    """MMEN as trained (``steer``, ``route``), and with every sample sent to each sensor (``steer_route<r>``)."""

    def __init__(self, mmen: MMEN) -> None:
        super().__init__()
        self.mmen = mmen

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self.mmen.forward_aux(cams, lidar)
        res = {"steer": out["steer"], "route": out["route"]}
        for r in range(N_SENSORS):
            forced = self.mmen.forward_aux(cams, lidar, route=torch.full_like(out["route"], r))
            res[f"steer_route{r}"] = forced["steer"]
            if r == LIDAR_INDEX:
                res["g_l_forced"] = forced["g_l"]
        return res


def _load(stage: str, paths, fingerprint: str) -> torch.nn.Module:
    from mmx_bench.train.checkpoints import load_stage_net

    return load_stage_net(stage, paths, fingerprint).eval()


def teacher_crop_metrics(preds: dict[int, dict[str, np.ndarray]]) -> dict[str, float]:
    p = preds[0]
    y = p["steer"].astype(np.float64)
    s_t, s_s = crop_start(torch.from_numpy(p["g_l_teacher"])), crop_start(torch.from_numpy(p["g_l"]))
    return {"test_mse_teacher_crop": float(np.mean((p["pred"] - y) ** 2)),
            "test_mse_student_crop": float(np.mean((p["steer_student"] - y) ** 2)),
            "test_gl_abs_diff": float(np.mean(np.abs(p["g_l"] - p["g_l_teacher"]))),
            "test_crop_overlap": float(1 - np.mean(np.minimum((s_t - s_s).abs().numpy(), WINDOW)) / WINDOW)}


def overlap_share(g_l: np.ndarray, case: int) -> np.ndarray:
    """Per frame, the share of the 150-column crop at ``g_l`` that ``case`` disables."""
    lo, hi = lidar_off_columns(case)
    s = crop_start(torch.from_numpy(g_l)).numpy()
    return np.clip(np.minimum(s + WINDOW, hi) - np.maximum(s, lo), 0, WINDOW) / WINDOW


def mmen_routes_metrics(preds: dict[int, dict[str, np.ndarray]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for case, p in preds.items():
        y = p["steer"].astype(np.float64)
        err = np.stack([(p[f"steer_route{r}"] - y) ** 2 for r in range(N_SENSORS)], 1)  # [N, 4]
        gate = float(np.mean((p["pred"] - y) ** 2))
        fixed = err.mean(0)
        out[f"test_mse_case{case}"] = gate
        for r, name in enumerate(SENSOR_NAMES):
            out[f"test_mse_case{case}_route_{name}"] = float(fixed[r])
        out[f"test_mse_case{case}_best_route"] = float(fixed.min())
        out[f"test_mse_case{case}_oracle"] = float(err.min(1).mean())
        out[f"test_regret_case{case}"] = gate - float(fixed.min())
        out[f"test_regret_oracle_case{case}"] = gate - float(err.min(1).mean())
        if case not in PARTIAL_LIDAR_CASES:
            continue
        share = overlap_share(p["g_l_forced"], case)
        to_lidar = p["route"] == LIDAR_INDEX
        hit = to_lidar & (share > 0)
        out[f"test_lidar_routed_case{case}"] = float(to_lidar.mean())
        out[f"test_crop_disabled_share_case{case}"] = float(share[to_lidar].mean()) if to_lidar.any() else np.nan
        out[f"test_crop_hits_disabled_case{case}"] = float(hit.mean())
        out[f"test_mse_case{case}_crop_hits_disabled"] = float(err[hit, LIDAR_INDEX].mean()) if hit.any() else np.nan
    return out


# name -> (build the evaluated module from the needed stages, cases, metrics from per-case predictions)
DIAGNOSES: dict[str, tuple[Callable[..., SteeringNet], tuple[int, ...], Callable[..., dict[str, float]]]] = {
    "teacher_crop": (lambda p, fp: TeacherCropped(_load("s13", p, fp), _load("s11", p, fp)), (0,),
                     teacher_crop_metrics),
    "mmen_routes": (lambda p, fp: ForcedRoutes(_load("s3", p, fp)), FAILURE_CASES, mmen_routes_metrics),
}


def run_diagnosis(stage: str, req: StageRequest, seed: int, data_dir: Path | None) -> Path:
    """A diagnosis stage of an opened request (``preflight.open_request``: profile, store and dataset checked)."""
    from mmx_bench.data.module import DriveDataModule
    from mmx_bench.train import checkpoints, evaluation, runtime

    cfg, profile, uri, data_path, fp = req.cfg, req.profile, req.uri, req.data_path, req.ds.fingerprint
    if cfg.diagnosis not in DIAGNOSES:
        raise checkpoints.StageError(f"stage {stage!r}: diagnosis {cfg.diagnosis!r} is not one of {sorted(DIAGNOSES)}")
    tag = profile_tag(profile.name, data_dir)
    paths = checkpoints.stage_paths(tag, seed)
    final = paths.final(stage)
    if checkpoints.already_finished(final, stage, seed, fp):
        return final
    t0 = time.time()
    build, cases, summarise = DIAGNOSES[cfg.diagnosis]
    net = build(paths, fp)  # refuses a missing or stale checkpoint before any evaluation
    rt = runtime.Runtime.of(profile, cfg)
    dm = DriveDataModule(data_path, batch_size=profile.train.batch_size, samples_per_bin=1, seed=seed,
                         eval_batch_size=profile.train.eval_batch_size)
    fn = runtime.output_fn(net, rt)
    preds = {c: evaluate.predict(fn, dm.test_dataloader(), c, fp, "test", rt.device) for c in cases}
    metrics = summarise(preds)
    metrics["wall_time_s"] = time.time() - t0
    work = paths.workdir(stage)
    work.mkdir(parents=True, exist_ok=True)
    pred_path = work / "predictions_test.csv"
    atomic_write_text(pred_path, evaluation.predictions_csv([evaluate.flatten_for_csv(p) for p in preds.values()]))
    tags = tracking.run_tags("diagnosis", stage, stage, tag, seed, fp)
    params = {"stage": stage, "needs": ",".join(cfg.needs), "data_dir": str(data_path),
              **{f"cfg.{a}": v for a, v in asdict(cfg).items()}}
    run_id = tracking.log_finished_run(tracking.experiment_name(profile.name), f"{stage}-seed{seed}", tags, params,
                                       {k: v for k, v in metrics.items() if np.isfinite(v)}, (pred_path,), uri)
    checkpoints.save_final(final, net, checkpoints.stage_meta(stage, cfg.network, fp, net, seed, tag, run_id, metrics))
    shown = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if "regret" in k or "crop" in k)
    print(f"[{stage} seed {seed}] done in {metrics['wall_time_s']:.0f}s: {shown}", flush=True)
    return final

