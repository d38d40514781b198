"""``make bench``'s inference half: latency and throughput of every Table III row, by batch size.

Every network of the registry with a Table III row is timed in one process with the same
thread settings (fp32, ``torch.set_num_threads(threads)``, inference mode), MMEN routed to
LiDAR, routed to the center camera, and on a real test batch with mixed routes. Each
network runs three ways: as written (``eager``), as the equivalent fused copy of
:func:`mmx_bench.nets.inference.optimize_for_inference` (``optimized``), and exported to ONNX
on ONNX Runtime's CPU execution provider (``onnxruntime``, :mod:`mmx_bench.deploy`; MMEN routes
in Python between its parts' sessions). The same treatment applies to every network before a
ratio is taken. The baseline and MMEN's routes are timed at every batch size of the curve
(1, 2, 4, ..., 256), the other networks at the smallest and largest.

Robustness on a shared machine: after a warm-up, the measurements are interleaved in rounds
(each round times every timing once with ``blocked_autorange``), so a burst of load hits all
timings alike; the reported median is the median of the rounds' medians. Speed-ups are taken
against ``baseline`` at the same batch and variant; FLOP ratios come from
:func:`mmx_bench.flops.counted_rows`, which counts on the eager model.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

import mmx_bench.bench.report as report  # the sibling module, not through the package (no cycle)
from mmx_bench import deploy, tracking
from mmx_bench.bench.inputs import MixedBatch, gate_routes, mixed_batch, random_batch, route_fractions
from mmx_bench.bench.parts import mmen_part_timings, onnx_part_timings
from mmx_bench.bench.runners import OnnxRunners, TorchRunners
from mmx_bench.bench.timing import FULL, QUICK, Rounds, Timing, measure, result_rows
from mmx_bench.config import results_root
from mmx_bench.io import atomic_write_text
from mmx_bench.nets import flop_rows
from mmx_bench.nets.inference import InferenceOptions

# Variants: None = the network as written (or, for onnxruntime, exported); otherwise the rewrite options.
ONNXRUNTIME = "onnxruntime"
MAIN_VARIANTS = ("eager", "optimized", ONNXRUNTIME)
VARIANTS: dict[str, InferenceOptions | None] = {
    "eager": None,
    "optimized": InferenceOptions(),
    ONNXRUNTIME: None,
    # The ablation (--ablation): each rewrite added in turn, and the ones the default leaves off.
    "fold_bn": InferenceOptions(presample=False, group_cameras=False, onednn=False),
    "fold_bn+presample": InferenceOptions(group_cameras=False, onednn=False),
    "fold_bn+presample+group": InferenceOptions(onednn=False),
    "optimized+channels_last": InferenceOptions(channels_last=True),
}
# The variant MMEN's batch-1 time is split into parts for (besides ONNX Runtime).
PART_VARIANTS = ("optimized",)
ABLATION_ROWS = ("baseline", "mmen_lidar", "mmen_camera")
CURVE_ROWS = ABLATION_ROWS  # timed at every batch size of the curve (and MMEN's mixed batch)
CURVE_BATCHES = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def build_timings(batches: tuple[int, ...], variants: tuple[str, ...], mixed: MixedBatch, mixed_net: torch.nn.Module,
                  mflops: dict[str, float], ablation_rows: tuple[str, ...] = ABLATION_ROWS,
                  onnx: OnnxRunners | None = None, rows: tuple[str, ...] | None = None) -> list[Timing]:
    """Every (row, batch, variant) to time: ``CURVE_ROWS`` at every batch, the other rows at the smallest and
    largest, ablation variants only ``ablation_rows`` at batch 1; ``rows`` (Table III row ids) keeps only those
    and the baseline. The ``onnxruntime`` variant runs ``onnx``."""
    timings = []
    for variant in variants:
        main = variant in MAIN_VARIANTS
        runners: TorchRunners | OnnxRunners
        if variant == ONNXRUNTIME:
            if onnx is None:
                raise ValueError("bench: the onnxruntime variant needs the exported networks (OnnxRunners)")
            runners = onnx
        else:
            runners = TorchRunners(VARIANTS[variant], mixed_net)
        for row, spec in flop_rows():
            if (not main and row.id not in ablation_rows) or (rows and row.id not in (*rows, "baseline")):
                continue
            if variant == ONNXRUNTIME and not deploy.exports(spec.id):
                continue
            for b in _row_batches(row.id, batches, main):
                cams, lidar = random_batch(b)
                fn = runners.call(spec.id, cams, lidar, row.route_tensor(b))
                timings.append(Timing(row.id, row.key or "-", b, variant, spec.stage, fn, mflops[row.id]))
        if main and max(batches) > 1:
            timings += _mixed_timings(batches, variant, runners, mixed, mixed_net, mflops)
    return timings


def _row_batches(row_id: str, batches: tuple[int, ...], main: bool) -> list[int]:
    """The batch sizes a row is timed at: a curve row at every one, the others at the smallest and largest;
    an ablation variant at batch 1 only."""
    ends = (min(batches), max(batches))
    return [b for b in batches if (main or b == 1) and (row_id in CURVE_ROWS or b in ends)]


def _mixed_timings(batches: tuple[int, ...], variant: str, runners: TorchRunners | OnnxRunners, mixed: MixedBatch,
                   mixed_net: torch.nn.Module, mflops: dict[str, float]) -> list[Timing]:
    """The trained MMEN on the mixed batch: not at batch 1 (there every sample takes one route)."""
    route = mixed.route if mixed.route is not None else gate_routes(mixed_net, mixed)
    lid, cam = route_fractions(route)
    m = lid * mflops["mmen_lidar"] + cam * mflops["mmen_camera"]
    out = []
    for b in (b for b in batches if b != 1):
        idx = torch.arange(b) % len(mixed.lidar)
        cams, lidar = mixed.cams[idx].contiguous(), mixed.lidar[idx].contiguous()
        forced = mixed.route[idx] if mixed.route is not None else None
        fn = runners.call("mmen", cams, lidar, forced, trained=True)
        out.append(Timing("mmen", "mixed", b, variant, "s3", fn, m))
    return out


def _load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def part_timings(variants: tuple[str, ...], runners: OnnxRunners | None) -> list[Timing]:
    """MMEN's parts at batch 1 under each part variant timed, and on ONNX Runtime."""
    parts = [t for v in PART_VARIANTS if v in variants for t in mmen_part_timings(v, VARIANTS[v])]
    return parts + (onnx_part_timings(runners) if runners is not None else [])


def training_half(out_dir: Path, threads: int, baseline_mflops: float, quick: bool,
                  ) -> tuple[list[dict[str, object]], str, list[Path]]:
    """The training bench: its rows, its section of bench.md, and ``bench_train.csv``."""
    from mmx_bench.bench import training

    rows, md = training.run_training_bench(threads, baseline_mflops=baseline_mflops, quick=quick)
    path = out_dir / "bench_train.csv"
    atomic_write_text(path, report.rows_csv(list(dict.fromkeys(k for r in rows for k in r)), rows))
    return rows, md, [path]


def run_bench(out_dir: Path, *, batches: tuple[int, ...] = CURVE_BATCHES, threads: int = 2, how: Rounds = FULL,
              ablation: bool = False, profile: str | None = None, log: bool = True, uri: str | None = None,
              mflops: dict[str, float] | None = None, training: bool = True, onnx: bool = True,
              rows: tuple[str, ...] | None = None) -> list[dict[str, object]]:
    """Measure, write ``bench.csv`` / ``bench.md`` / ``bench_batch.png`` under ``out_dir``, log to MLflow (the
    exported ONNX files as artifacts); returns the rows.

    ``mflops`` (per Table III row, paper convention) defaults to counting with fvcore on the eager
    models; tests pass known counts to skip the tracing. ``onnx=False`` leaves the onnxruntime variant out;
    ``rows`` times only those Table III rows (and the baseline).
    """
    from mmx_bench import flops

    if log:
        tracking.check_tracking_uri(uri)
    torch.set_num_threads(threads)
    if mflops is None:
        mflops = {r.network: r.mflops for r in flops.counted_rows()}
    stages = {row.id: spec.stage for row, spec in flop_rows()} | {"mmen": "s3"}
    mixed, mixed_net = mixed_batch(max(batches), profile)
    main = MAIN_VARIANTS if onnx else tuple(v for v in MAIN_VARIANTS if v != ONNXRUNTIME)
    variants = main + (tuple(v for v in VARIANTS if v not in MAIN_VARIANTS) if ablation else ())
    with tempfile.TemporaryDirectory(prefix="mmx-onnx-") as onnx_tmp:
        onnx_dir = Path(onnx_tmp)
        runners = OnnxRunners(onnx_dir, mixed_net, threads) if onnx else None
        timings = build_timings(batches, variants, mixed, mixed_net, mflops, onnx=runners, rows=rows)
        parts = part_timings(variants, runners) if 1 in batches else []
        timings += parts
        load_before = _load()
        print(f"bench: {len(timings)} timings, {how.rounds} rounds, {threads} threads (load {load_before})",
              flush=True)
        measure(timings, threads, how)
        result = result_rows(timings[: len(timings) - len(parts)], mflops["baseline"], threads)
        train_rows, training_md, artifacts = training_half(out_dir, threads, mflops["baseline"], how.quick) \
            if training else ([], "", [])
        figure = report.batch_figure(result, out_dir / "bench_batch.png")
        if figure is not None:
            artifacts.append(figure)
        csv_path, md_path = report.write_bench(result, out_dir, mixed.source, threads, f"{load_before} / {_load()}",
                                               (report.parts_markdown(parts, result) if parts else "") + training_md)
        print(md_path.read_text())
        if log:
            params = {"threads": threads, "rounds": how.rounds, "min_run_time_s": how.min_run_time,
                      "warmup": how.warmup, "batches": " ".join(map(str, batches)), "torch": torch.__version__,
                      "dtype": "float32", "mixed_batch": mixed.source[:250]}
            exported = tuple(sorted(onnx_dir.glob("*.onnx")))
            options = {v: o.label() for v, o in VARIANTS.items() if o is not None}
            report.log_bench(result, stages, params, (csv_path, md_path, *artifacts), exported, uri, options)
            if train_rows:
                report.log_training(train_rows, params, (md_path, *artifacts), uri)
            print(f"logged to experiment {tracking.BENCH_EXPERIMENT} at {uri or tracking.tracking_uri()}")
    print(f"wrote {csv_path} and {md_path}")
    return result


def main(args: argparse.Namespace) -> list[dict[str, object]]:
    """``mmx-bench bench`` (the command line parses the arguments; this module does not import it)."""
    batches = tuple(int(b) for b in args.batches.split()) if args.batches else CURVE_BATCHES
    how = Rounds(rounds=args.rounds, min_run_time=args.min_run_time)
    if args.quick:
        batches, how = (1, 8), QUICK
    return run_bench(Path(args.out) if args.out else results_root(), batches=batches, threads=args.threads,
                     how=how, ablation=args.ablation,
                     profile=args.profile, log=not args.no_mlflow, training=not args.no_training,
                     onnx=not args.no_onnx)
