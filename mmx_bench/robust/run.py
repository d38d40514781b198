"""Evaluate one trained network of one seed under every corruption and severity, and record it in MLflow.

``mmx-bench robustness-net NETWORK --profile P --seed S`` (a make file target per network and seed):
loads the network's final checkpoint, runs the one evaluation loop (:func:`mmx_bench.evaluate.predict`,
case 0) on the clean test split and on each corruption of it, and logs one run with
``mmx.kind = robustness`` and ``mmx.robustness`` (the corruptions' digest): metrics ``mse_clean`` and
``mse_<corruption>_s<severity>``, ``nonfinite_<corruption>_s<severity>`` (the non-finite values the
network read as "no return"), and for a network that routes (MMEN) the share of test samples routed
to each sensor, ``select_clean_<sensor>`` and ``select_<corruption>_s<severity>_<sensor>``. The
target file is written last. The evaluation uses the profile's ``robustness.test_samples`` test samples
spread evenly over the split (all if unset; ``test_samples`` overrides it), the same for every network.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mmx_bench import evaluate, tracking
from mmx_bench.robust.corruptions import CORRUPTIONS, SCALES, SEVERITIES, Source, corrupted, digest

if TYPE_CHECKING:
    from collections.abc import Iterable

    from mmx_bench.train.runtime import OutputFn

SPLIT = "test"


def robustness_networks() -> list[str]:
    """The networks measured: those that drive (every Table III network: the references, BL, NG, SD,
    LiDAR with gating, MMEN and the top-2 extension), from the registry."""
    from mmx_bench.drive.run import drive_networks

    return drive_networks()


def _metrics(pred: dict[str, np.ndarray], key: str) -> dict[str, float]:
    """The metrics of one evaluation: ``key`` is ``clean`` or ``<corruption>_s<severity>``."""
    out = {f"mse_{key}": evaluate.mse(pred)}
    if "nonfinite" in pred:
        out[f"nonfinite_{key}"] = float(pred["nonfinite"].sum())
    if "route" in pred:
        out |= {f"select_{key}_{s}": v for s, v in evaluate.selection_fractions(pred["route"]).items()}
    return out


def robustness_metrics(fn: OutputFn, loader: Iterable, src: Source, device: str = "cpu") -> dict[str, float]:
    """Every metric of the run (module docstring) for ``fn(cams, lidar) -> outputs`` over ``loader``."""
    out = _metrics(evaluate.predict(fn, loader, 0, src.fingerprint, src.split, device), "clean")
    for name in CORRUPTIONS:
        for sev in SEVERITIES:
            pred = evaluate.predict(fn, corrupted(loader, name, sev, src), 0, src.fingerprint, src.split, device)
            out |= _metrics(pred, f"{name}_s{sev}")
    return out


def sample_rows(n: int, test_samples: int | None) -> np.ndarray:
    """Every test sample, or ``test_samples`` of them spread evenly over the split (the same for every network)."""
    if test_samples is None or test_samples >= n:
        return np.arange(n)
    if test_samples < 1:
        raise ValueError(f"test_samples {test_samples}: expected 1 or more (or none: every test sample)")
    return np.unique(np.linspace(0, n - 1, test_samples).round().astype(np.int64))


def robustness_network(network: str, profile: str, seed: int, data: Path | None = None,
                       test_samples: int | None = None) -> Path:
    from mmx_bench.data.batches import DriveDataset, batch_loader
    from mmx_bench.train import checkpoints, runtime

    if network not in robustness_networks():
        raise ValueError(f"network {network!r} is not measured for robustness: expected one of "
                         f"{robustness_networks()}")
    trained = checkpoints.load_trained(network, profile, seed, data)
    prof, ds, path = trained.profile, trained.dataset, trained.dataset.path
    rt = runtime.Runtime.of(prof)
    test = DriveDataset(path, SPLIT)
    rows = sample_rows(len(test), test_samples if test_samples is not None else prof.robustness.test_samples)
    loader = batch_loader(test, prof.train.eval_batch_size, sampler=rows.tolist())
    n = len(CORRUPTIONS) * len(SEVERITIES)
    print(f"[robustness] {network} seed {seed}: clean and {len(CORRUPTIONS)} corruptions x {len(SEVERITIES)} "
          f"severities on {len(rows)} of {len(test)} test samples", flush=True)
    t0 = time.perf_counter()
    metrics = robustness_metrics(runtime.output_fn(trained.net, rt), loader, Source.of(path, SPLIT), rt.device)
    wall = time.perf_counter() - t0
    tags = trained.run_tags("robustness") | {"mmx.robustness": digest()}
    params = {f"robustness.{k}": " ".join(map(str, levels)) for k, (_, _, levels) in SCALES.items()}
    run_id = tracking.log_finished_run(tracking.experiment_name(profile), f"robustness {network} seed{seed}", tags,
                                       params, metrics | {"wall_time_s": wall, "test_samples": float(len(rows))},
                                       dataset=ds)
    worst = max((k for k in metrics if k.startswith("mse_") and k != "mse_clean"), key=metrics.get)
    print(f"[robustness] {network} seed {seed}: clean MSE {metrics['mse_clean']:.4f}, worst "
          f"{worst.removeprefix('mse_')} {metrics[worst]:.4f}; {n + 1} evaluations in {wall:.0f} s", flush=True)
    return trained.finish("robustness", {"run": run_id, "robustness": digest()})
