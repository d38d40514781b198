"""``make bench``'s training half: training speed, what the data path costs, and the machine's peaks.

- Simulator frames/s: a small dataset simulated into a temporary folder (the data it then trains on).
- Matmul peak: ``torch.mm`` of 2048 x 2048 in fp32 and bf16 with the benchmark's threads.
- Training samples/s of ``baseline`` and of stage ``s3`` through the same Lightning ``fit`` as a real
  stage, once fed by the real DataModule (memory-mapped reads, balanced sampler, collation, the
  training draws; the profile's workers) and once fed one batch held in memory. The difference
  is the data path's cost; the masking itself runs inside the training step in both, and is
  timed on its own as well.
- Achieved training GFLOP/s per stage, beside the matmul peak of the same dtype: the baseline's 3 x its
  forward FLOPs (forward + backward, the usual estimate) x samples/s; s3's frozen gates once (forward only)
  and the chosen expert and head 3 x, weighted by the routes its batches took.

Runs interleave the variants in rounds and report medians, like the inference half.
"""

from __future__ import annotations

import math
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import lightning as L
import torch
from torch.utils import benchmark
from torch.utils.data import DataLoader

from mmx_bench.config import DataConfig, load_stage
from mmx_bench.io import markdown_table
from mmx_bench.sensors import CENTER_CAM, LIDAR_INDEX

TRAIN_STAGES = ("baseline", "s3")


@dataclass
class TrainCase:
    stage: str
    precision: str  # a Lightning precision: 32-true | bf16-mixed
    channels_last: bool
    source: str  # loader (the real data path) | memory (one batch held in memory)
    rates: list[float] = field(default_factory=list)  # samples/s per round
    lidar_shares: list[float] = field(default_factory=list)  # s3: the share of samples routed to LiDAR, per round

    @property
    def label(self) -> str:
        return f"{self.precision}{' + channels_last' if self.channels_last else ''}"


def simulate_bench_data(folder: Path, train_frames: int, workers: int = 2) -> tuple[Path, float]:
    """A small simulated dataset for the training runs, and the simulator's frames/s writing it."""
    from mmx_bench.sim.generate import simulate_dataset

    cfg = DataConfig(train=train_frames, val=64, test=64, seed=123, maps_train=2, maps_val=1, maps_test=1)
    t0 = time.perf_counter()
    path = simulate_dataset(folder / "bench-data", cfg, workers=workers, progress=False)
    return path, (cfg.train + cfg.val + cfg.test) / (time.perf_counter() - t0)


def matmul_gflops(dtype: torch.dtype, threads: int, n: int = 2048, min_run_time: float = 1.0) -> float:
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    t = benchmark.Timer("torch.mm(a, b)", globals={"torch": torch, "a": a, "b": b}, num_threads=threads)
    return 2 * n**3 / t.blocked_autorange(min_run_time=min_run_time).median / 1e9


class StepThroughput(L.Callback):
    """Samples/s over the training batches after ``skip`` warm-up batches (fetch + step)."""

    def __init__(self, skip: int) -> None:
        self.skip, self.t0, self.t1, self.n = skip, math.nan, math.nan, 0

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs: object,
                           batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        now = time.perf_counter()
        if batch_idx == self.skip - 1:
            self.t0 = now
        elif batch_idx >= self.skip:
            self.t1, self.n = now, self.n + int(batch["steer"].shape[0])

    @property
    def rate(self) -> float:
        return self.n / (self.t1 - self.t0)


def s3_training_mflops() -> dict[int, float]:
    """Training MFLOPs per sample of stage s3 on each of MMEN's routes (paper convention, batch 1): the frozen
    gates' forward once, the chosen expert and the head 3 x their forward (forward + backward)."""
    from mmx_bench.flops import count_flops, example_inputs, row_module
    from mmx_bench.nets import network_spec

    spec = network_spec("mmen")
    net = spec.cls().eval()
    cams, lidar = example_inputs(1)
    main_gate = count_flops(net.main_gate, (cams, lidar)).paper / 1e6
    lidar_gate = count_flops(net.lidar_gate, (lidar,)).paper / 1e6
    out = {}
    for row in spec.rows:  # one LiDAR route and one camera route: the three cameras cost alike
        total = count_flops(row_module(row, spec), (cams, lidar)).paper / 1e6
        frozen = main_gate + (lidar_gate if row.route == LIDAR_INDEX else 0.0)
        out[int(row.route)] = frozen + 3 * (total - frozen)
    return out


def train_rate(case: TrainCase, data: Path, batch: int, steps: int, skip: int, num_workers: int) -> float:
    """Training samples/s of ``case.stage`` (random weights; its frozen parts frozen) for ``steps`` batches;
    for s3 the share of samples its main gate routed to LiDAR goes to ``case.lidar_shares``."""
    from mmx_bench.data.batches import batch_loader
    from mmx_bench.data.bins import STEER_BINS
    from mmx_bench.data.module import DriveDataModule
    from mmx_bench.train.checkpoints import build_net
    from mmx_bench.train.modules import StageModule
    from mmx_bench.train.runtime import quiet_lightning, resolve_precision

    quiet_lightning()
    cfg = load_stage(case.stage)
    torch.manual_seed(0)
    net = build_net(cfg)
    per_bin = math.ceil(steps * batch / len(STEER_BINS)) + 1  # enough balanced samples for the steps
    dm = DriveDataModule(data, batch_size=batch, samples_per_bin=per_bin, seed=0, num_workers=num_workers)
    module = StageModule(net, cfg, 0, dm.fingerprint, None, channels_last=case.channels_last)
    loader = dm.train_dataloader()
    if case.source == "memory":
        one = next(iter(batch_loader(dm.data("train"), batch, dm.train_sampler())))
        loader = DataLoader([one] * steps, batch_size=None)  # the same collated batch, no reads
    timer = StepThroughput(skip)
    routes: list[torch.Tensor] = []
    if hasattr(net, "main_gate"):
        net.main_gate.register_forward_hook(lambda m, i, o: routes.append(o.argmax(1)))
    trainer = L.Trainer(max_steps=steps, limit_val_batches=0, num_sanity_val_steps=0, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        accelerator="cpu", devices=1, precision=resolve_precision(case.precision, "cpu"),
                        callbacks=[timer])
    trainer.fit(module, train_dataloaders=loader)
    if routes:
        case.lidar_shares.append(float((torch.cat(routes) == LIDAR_INDEX).float().mean()))
    return timer.rate


def masking_ms(data: Path, batch: int, cases: list[int], threads: int) -> float:
    """Milliseconds per batch of the training draws and the failure masks (part of every step)."""
    from mmx_bench.data.module import DriveDataModule
    from mmx_bench.sensors import apply_failure, train_draws

    dm = DriveDataModule(data, batch_size=batch, samples_per_bin=batch, seed=0)
    b = next(iter(dm.train_dataloader()))

    def run() -> None:
        case, cam = train_draws(0, 0, b["index"], cases)
        apply_failure(b["cams"], b["lidar"], case, cam)

    t = benchmark.Timer("run()", globals={"run": run}, num_threads=threads)
    return 1e3 * t.blocked_autorange(min_run_time=0.5).median


def run_training_bench(threads: int = 2, rounds: int = 3, batch: int = 64, steps: int = 24, skip: int = 4,
                       num_workers: int = 0, train_frames: int = 1024, baseline_mflops: float | None = None,
                       quick: bool = False) -> tuple[list[dict[str, object]], str]:
    """Rows for ``bench_train.csv`` and the markdown section for ``bench.md``."""
    torch.set_num_threads(threads)
    peak_n = 2048
    if quick:  # a check of the pipeline; an emulated bf16 matmul of 2048 x 2048 alone takes a minute
        rounds, steps, skip, train_frames, batch, peak_n = 1, 4, 1, 96, 8, 256
    # fp32 + channels_last is what the cpu profile trains; bf16 beside it on the baseline (a CPU with AMX / AVX-512
    # BF16 trains it about 2.2x as fast, one without emulates it, slower than fp32)
    cases = [TrainCase("baseline", "32-true", True, "memory"), TrainCase("baseline", "32-true", True, "loader"),
             TrainCase("baseline", "bf16-mixed", True, "memory"), TrainCase("s3", "32-true", True, "memory"),
             TrainCase("s3", "32-true", True, "loader")]
    with tempfile.TemporaryDirectory(prefix="mmx-bench-") as tmp:
        print(f"bench: simulating {train_frames} frames for the training runs", flush=True)
        data, fps = simulate_bench_data(Path(tmp), train_frames, workers=min(threads, 2))
        peaks = _matmul_peaks(threads, peak_n, min_run_time=0.1 if quick else 1.0)
        mask_ms = {s: masking_ms(data, batch, load_stage(s).cases, threads) for s in TRAIN_STAGES}
        for r in range(rounds):
            for c in cases[r % len(cases):] + cases[: r % len(cases)]:  # rotated each round, like the inference half
                c.rates.append(train_rate(c, data, batch, steps, skip, num_workers))
            print(f"bench: training round {r + 1}/{rounds} done", flush=True)
    rate = {(c.stage, c.precision, c.source): statistics.median(c.rates) for c in cases}
    s3_mflops = s3_training_mflops()
    rows = []
    for c in cases:
        sps = rate[(c.stage, c.precision, c.source)]
        mem = rate.get((c.stage, c.precision, "memory"), math.nan)
        row = {"stage": c.stage, "precision": c.label, "source": c.source, "batch": batch,
               "samples_per_s": round(sps, 2), "data_path_overhead_pct": round(100 * (mem / sps - 1), 1),
               "masking_ms_per_batch": round(mask_ms[c.stage], 3), "rounds": len(c.rates), "threads": threads,
               "workers": num_workers}
        mflops = _train_mflops(c, baseline_mflops, s3_mflops)
        if mflops is not None:
            row |= {"train_mflops_per_sample": round(mflops, 2), "train_gflops": round(mflops * sps / 1e3, 1),
                    "matmul_peak_gflops": round(peaks[c.precision], 1)}
        rows.append(row)
    return rows, training_markdown(rows, fps, peaks, peak_n, batch, threads, num_workers, mask_ms, rate)


def _train_mflops(c: TrainCase, baseline_mflops: float | None, s3_mflops: dict[int, float]) -> float | None:
    """Training MFLOPs per sample of the case's stage (the baseline: 3 x forward; s3: by its route mix)."""
    if c.stage == "baseline":
        return 3 * baseline_mflops if baseline_mflops else None
    if c.stage == "s3" and c.lidar_shares:
        share = statistics.median(c.lidar_shares)
        return share * s3_mflops[LIDAR_INDEX] + (1 - share) * s3_mflops[CENTER_CAM]
    return None


def _matmul_peaks(threads: int, n: int, min_run_time: float) -> dict[str, float]:
    """fp32 and bf16 matmul GFLOP/s. Without native bf16 the bf16 row trains in fp32 (the suite's fallback),
    so its peak is fp32's; timing the emulated bf16 matmul would only cost minutes."""
    from mmx_bench.train.runtime import cpu_has_native_bf16

    fp32 = matmul_gflops(torch.float32, threads, n=n, min_run_time=min_run_time)
    native = cpu_has_native_bf16()
    return {"32-true": fp32,
            "bf16-mixed": matmul_gflops(torch.bfloat16, threads, n=n, min_run_time=min_run_time) if native else fp32}


def _gflops(x: float) -> str:
    """Whole GFLOP/s, but two digits below 10: an emulated bf16 peak of 0.3 must not read as 0."""
    return f"{x:.0f}" if x >= 10 else f"{x:.2g}"


def training_markdown(rows: list[dict[str, object]], fps: float, peaks: dict[str, float], peak_n: int, batch: int,
                      threads: int, workers: int, mask_ms: dict[str, float],
                      rate: dict[tuple[str, str, str], float]) -> str:
    from mmx_bench.train.runtime import cpu_has_native_bf16

    table = markdown_table(
        ("stage", "precision", "data", "samples/s", "data path cost", "training GFLOP/s", "matmul peak"),
        [(r["stage"], r["precision"], "real DataModule" if r["source"] == "loader" else "one batch in memory",
          f"{r['samples_per_s']:.1f}", f"{r['data_path_overhead_pct']:+.1f}%" if r["source"] == "loader" else "",
          f"{r['train_gflops']:.0f}" if "train_gflops" in r else "",
          _gflops(r["matmul_peak_gflops"]) if "matmul_peak_gflops" in r else "") for r in rows],
        "lllrrrr")
    fp32 = rate[("baseline", "32-true", "memory")]
    bf16 = rate[("baseline", "bf16-mixed", "memory")]
    native = cpu_has_native_bf16()
    return (f"\n## Training (batch {batch}, {threads} threads, Adam, Lightning fit)\n\n"
            f"Simulator: {fps:.0f} frames/s ({min(threads, 2)} workers, writing included), simulating the data the "
            f"runs below train on.\n"
            f"Matmul peak ({peak_n} x {peak_n}, {threads} threads): fp32 {_gflops(peaks['32-true'])} GFLOP/s"
            + (f", bf16 {_gflops(peaks['bf16-mixed'])} GFLOP/s.\nbf16 autocast trains the baseline "
               f"{bf16 / fp32:.2f}x as fast as fp32 (both channels_last: {bf16:.0f} vs {fp32:.0f} samples/s).\n"
               if native else
               " (the bf16 row's too: no native bf16 here).\nThis CPU has no native bf16 (AVX-512 BF16 / AMX): "
               "the bf16 row trained in fp32, the suite's fallback, so it measures nothing of bf16.\n") +
            f"Data path cost = samples/s with one batch in memory / samples/s with the real DataModule - 1 "
            f"(DataLoader workers: {workers}); the training draws and masks, inside every step, take "
            + ", ".join(f"{ms:.1f} ms per batch for {s}" for s, ms in mask_ms.items()) + ".\n"
            "Training GFLOP/s = training MFLOPs per sample (paper convention) x samples/s: the baseline's 3 x its "
            "forward (forward + backward); s3's frozen gates once and the chosen expert and head 3 x, weighted by "
            "the share of samples its (random-weight) main gate routed to LiDAR (`train_mflops_per_sample` in "
            "bench_train.csv).\n\n" + table)
