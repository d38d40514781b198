"""``make bench``: latency at batch 1 and throughput at a large batch, for every Table III row.

Every network of the registry with a Table III row is timed in one process with the same
thread settings (fp32, ``torch.set_num_threads(threads)``, inference mode), MMEN routed to
LiDAR, routed to the center camera, and on a real test batch with mixed routes. Each
network runs twice: as written (``eager``) and as the equivalent fused copy of
:func:`mmx_bench.nets.inference.optimize_for_inference` (``optimized``); the same rewrite is
applied to every network before a ratio is taken.

Robustness on a shared machine: after a warm-up, the measurements are interleaved in rounds
(each round times every case once with ``blocked_autorange``), so a burst of load hits all
cases alike; the reported median is the median of the rounds' medians. Speed-ups are taken
against ``baseline`` at the same batch and variant; FLOP ratios come from
:func:`mmx_bench.flops.flops_rows`, which counts on the eager model.
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cache, partial
from pathlib import Path

import torch
from torch.utils import benchmark

from mmx_bench import tracking
from mmx_bench.config import data_root, results_root, runs_root
from mmx_bench.io import atomic_write_text, markdown_table
from mmx_bench.nets import create_network, flop_rows
from mmx_bench.nets.inference import InferenceOptions, optimize_for_inference
from mmx_bench.sensors import CAMS_SHAPE, LIDAR, LIDAR_SHAPE, N_CAMS, SENSOR_NAMES

COLUMNS = ("network", "route", "batch", "median_ms", "throughput_sps", "speedup_vs_baseline",
           "flop_ratio_vs_baseline")
EXTRA_COLUMNS = ("variant", "pct_of_flop_ratio", "iqr_ms", "rounds", "threads")
# Variants: None = the network as written; otherwise the rewrite options.
VARIANTS: dict[str, InferenceOptions | None] = {
    "eager": None,
    "optimized": InferenceOptions(),
    # The ablation (--ablation): each rewrite added in turn, and the ones the default leaves off.
    "fold_bn": InferenceOptions(presample=False, group_cameras=False, onednn=False),
    "fold_bn+presample": InferenceOptions(group_cameras=False, onednn=False),
    "fold_bn+presample+group": InferenceOptions(onednn=False),
    "optimized+channels_last": InferenceOptions(channels_last=True),
    "fold_bn+presample+group+compile": InferenceOptions(onednn=False, compile=True),
    "fold_bn+presample+group+compile+cpp_wrapper": InferenceOptions(onednn=False, compile=True, cpp_wrapper=True),
}
# The variants MMEN's batch-1 time is split into parts for: the default, and (--ablation) the fastest.
PART_VARIANTS = ("optimized", "fold_bn+presample+group+compile+cpp_wrapper")
ABLATION_ROWS = ("baseline", "mmen_lidar", "mmen_camera")
CAMERA_ROUTE = 1  # the center camera, as flops.py counts mmen_camera


@dataclass
class Case:
    network: str  # Table III row id (mmen_lidar, mmen_camera) or mmen for the mixed batch
    route: str  # lidar | camera | mixed for MMEN, - otherwise
    batch: int
    variant: str
    stage: str
    fn: Callable[[], object]
    mflops: float  # per sample, paper convention, eager model
    times: list[float] = field(default_factory=list)  # per round: the median seconds per call


# --- inputs ------------------------------------------------------------------------------
def random_batch(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw inputs of the right shapes; the reference networks' cost does not depend on values."""
    g = torch.Generator().manual_seed(seed)
    cams = torch.randint(0, 256, (batch, *CAMS_SHAPE), dtype=torch.uint8, generator=g)
    return cams, torch.rand(batch, *LIDAR_SHAPE, generator=g)


def paper_route_mix(batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The failure case of sample i is 1 + i % 5 and its route the paper's choice for that case.

    The paper (Sec. IV, Fig. 7): with LiDAR enabled (cases 1, 3, 4, 5) the gate picks LiDAR;
    with LiDAR off (case 2) a camera, here the three in turn.
    """
    i = torch.arange(batch)
    case = 1 + i % 5
    route = torch.where(case == 2, (i // 5) % N_CAMS, torch.full_like(i, LIDAR))
    return case, route


@dataclass
class MixedBatch:
    cams: torch.Tensor
    lidar: torch.Tensor
    route: torch.Tensor | None  # None: the trained main gate decides; else forced
    source: str  # one line for the tables


def mixed_batch(batch: int, profile: str | None) -> tuple[MixedBatch, torch.nn.Module]:
    """A real test batch under failure cases 1-5 and the trained MMEN, else a forced mix.

    With a trained ``runs/<profile>/seed0/s3.pt`` and its dataset, the first ``batch`` test
    samples get case 1 + i % 5 (case 1's camera as at evaluation) and the trained main gate
    routes them. If no checkpoint exists, or its gate sends the whole batch one way (so the
    batch is not mixed), the routes are forced to :func:`paper_route_mix`.
    """
    from mmx_bench.data.format import open_dataset
    from mmx_bench.sensors import apply_failure, eval_camera_choice

    net = create_network("mmen").eval()
    case, forced = paper_route_mix(batch)
    for prof in [profile] if profile else ["paper", "cpu", "tiny"]:
        ckpt = runs_root() / prof / "seed0" / "s3.pt"
        data = data_root() / prof
        if not (ckpt.is_file() and (data / "manifest.json").is_file()):
            continue
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        net.load_state_dict(state["state_dict"])
        ds = open_dataset(data)
        test = ds.split("test")
        n = min(batch, len(test))
        idx = torch.arange(batch) % n  # a test split smaller than the batch is repeated
        cams = torch.from_numpy(test.cams[:n].copy())[idx]
        lidar = torch.from_numpy(test.lidar[:n].astype("float32"))[idx]
        cams, lidar = apply_failure(cams, lidar, case, eval_camera_choice(ds.fingerprint, "test", idx))
        with torch.inference_mode():
            route = net.forward_aux(cams, lidar)["route"]
        if route.unique().numel() > 1:
            return MixedBatch(cams, lidar, None, f"trained MMEN ({prof}/seed0/s3.pt) on {batch} test samples, "
                                                 f"cases 1-5 in turn: {_mix_text(route)}"), net
        return MixedBatch(cams, lidar, forced, f"{prof}/seed0/s3.pt routes every test sample to "
                                               f"{SENSOR_NAMES[int(route[0])]}; routes forced to the paper's mix "
                                               f"on its test inputs: {_mix_text(forced)}"), net
    cams, lidar = random_batch(batch, seed=1)
    return MixedBatch(cams, lidar, forced, f"no trained MMEN: random inputs, routes forced to the paper's mix: "
                                           f"{_mix_text(forced)}"), net


def _mix_text(route: torch.Tensor) -> str:
    counts = torch.bincount(route, minlength=len(SENSOR_NAMES)).tolist()
    return ", ".join(f"{SENSOR_NAMES[i]} {100 * c / len(route):.0f}%" for i, c in enumerate(counts))


def route_fractions(route: torch.Tensor) -> tuple[float, float]:
    """(LiDAR, camera) fractions of a batch's routes."""
    lidar = float((route == LIDAR).double().mean())
    return lidar, 1.0 - lidar


# --- cases ---------------------------------------------------------------------------------
def build_cases(batches: tuple[int, ...], variants: tuple[str, ...], mixed: MixedBatch, mixed_net: torch.nn.Module,
                mflops: dict[str, float], ablation_rows: tuple[str, ...] = ABLATION_ROWS,
                main_variants: tuple[str, ...] = ("eager", "optimized")) -> list[Case]:
    """Every (row, batch, variant) to time. Ablation variants time only ``ablation_rows`` at batch 1."""
    cases = []
    for variant in variants:
        opts = VARIANTS[variant]
        prepare = (lambda m: m.eval()) if opts is None else (lambda m, o=opts: optimize_for_inference(m, o))
        nets: dict[str, torch.nn.Module] = {}
        for row, spec in flop_rows():
            if variant not in main_variants and row.id not in ablation_rows:
                continue
            if spec.id not in nets:
                nets[spec.id] = prepare(spec.cls())
            net = nets[spec.id]
            for b in batches:
                if variant not in main_variants and b != 1:
                    continue
                cams, lidar = random_batch(b)
                if row.route is None:
                    fn = _call(net, cams, lidar)
                    route = "-"
                else:
                    fn = _call(net, cams, lidar, torch.full((b,), row.route, dtype=torch.long))
                    route = "lidar" if row.route == LIDAR else "camera"
                cases.append(Case(row.id, route, b, variant, spec.stage, fn, mflops[row.id]))
        if variant in main_variants and max(batches) > 1:
            # The mixed batch: large batches only (at batch 1 every sample takes one route).
            net = prepare(mixed_net)
            route = mixed.route if mixed.route is not None else _routes(mixed_net, mixed)
            lid, cam = route_fractions(route)
            m = lid * mflops["mmen_lidar"] + cam * mflops["mmen_camera"]
            for b in batches:
                if b == 1:
                    continue
                n = len(mixed.lidar)
                idx = torch.arange(b) % n
                cams, lidar = mixed.cams[idx].contiguous(), mixed.lidar[idx].contiguous()
                forced = mixed.route[idx] if mixed.route is not None else None
                cases.append(Case("mmen", "mixed", b, variant, "s3", _call(net, cams, lidar, forced), m))
    return cases


def mmen_parts(net: torch.nn.Module, wrap: Callable[[Callable[..., object]], Callable[..., object]] = lambda f: f,
               ) -> dict[str, tuple[Callable[..., object], tuple[torch.Tensor, ...]]]:
    """MMEN's parts at batch 1, each as (callable, inputs): what each route is made of."""
    from mmx_bench.nets.experts import lidar_branch
    from mmx_bench.sensors import crop_lidar

    cams, lidar = random_batch(1)
    g_l = torch.zeros(1)
    return {
        "main gate (every sample)": (wrap(net.main_gate), (cams, lidar)),
        "G^L": (wrap(net.lidar_gate), (lidar,)),
        "crop at g_L": (wrap(crop_lidar), (lidar, g_l)),
        "LiDAR expert (on the crop)": (wrap(net.lidar_expert), (crop_lidar(lidar, g_l),)),
        "G^L + crop + LiDAR expert": (wrap(partial(lidar_branch, net.lidar_gate, net.lidar_expert)), (lidar,)),
        "camera expert (center)": (wrap(net.cam_experts[CAMERA_ROUTE]),
                                   (cams[:, CAMERA_ROUTE].float().div_(255.0),)),
        "head": (wrap(net.head), (torch.zeros(1, net.head.net[0].in_features),)),
    }


@cache
def part_mflops() -> dict[str, float]:
    """Each part's MFLOPs (paper convention), counted with fvcore on the eager network."""
    from mmx_bench.flops import count_flops

    out = {}
    for name, (fn, args) in mmen_parts(create_network("mmen").eval()).items():
        out[name] = count_flops(fn, args).paper / 1e6 if isinstance(fn, torch.nn.Module) else math.nan
    return out


def mmen_part_cases(variant: str = "optimized") -> list[Case]:
    """MMEN's parts at batch 1 under one variant: where the time of each route goes.

    The main gate runs on every sample whatever the route, so its time is a floor under both
    routes' latency; the LiDAR route adds G^L, the crop and the LiDAR expert, the camera route
    one camera expert. Under a compiled variant each part is compiled on its own.
    """
    from mmx_bench.nets.inference import Compiled

    opts = VARIANTS[variant]
    if opts is None:
        raise ValueError(f"bench parts: {variant!r} is not a rewrite variant")
    net = optimize_for_inference(create_network("mmen"), replace(opts, compile=False, cpp_wrapper=False))
    wrap = (lambda f: Compiled(f, cpp_wrapper=opts.cpp_wrapper)) if opts.compile else (lambda f: f)
    mflops = part_mflops()
    return [Case(name, "-", 1, variant, "s3", partial(fn, *args), mflops.get(name, math.nan))
            for name, (fn, args) in mmen_parts(net, wrap).items()]


def parts_markdown(cases: list[Case], rows: list[dict[str, object]]) -> str:
    variants = list(dict.fromkeys(c.variant for c in cases))
    ms = {(c.network, c.variant): 1e3 * statistics.median(c.times) for c in cases}
    # The whole routes at batch 1, from the result rows: latency per (row, variant), MFLOPs and FLOP ratio per row.
    b1 = [r for r in rows if r["batch"] == 1]
    ms |= {(str(r["network"]), str(r["variant"])): float(r["median_ms"]) for r in b1}  # type: ignore[arg-type]
    mflops = {c.network: c.mflops for c in cases} | {str(r["network"]): float(r["mflops"]) for r in b1}  # type: ignore[arg-type]
    ratio = {str(r["network"]): float(r["flop_ratio_vs_baseline"]) for r in b1}  # type: ignore[arg-type]

    def cell(x: float | None, digits: int = 3) -> str:
        return "" if x is None or math.isnan(x) else f"{x:.{digits}f}"

    def line(label: str, name: str) -> tuple[str, ...]:
        out = [label, cell(mflops[name], 2)]
        for v in variants:
            t = ms.get((name, v))
            out += [cell(t), cell(mflops[name] / t if t else None, 0)]  # MFLOP per ms = GFLOP/s
        return tuple(out)

    out = [line(c.network, c.network) for c in cases if c.variant == variants[0]]
    out += [line(f"whole route: {n}", n) for n in ("mmen_lidar", "mmen_camera", "baseline") if n in mflops]
    for n in ("mmen_lidar", "mmen_camera"):
        budget = [ms[("baseline", v)] / (0.8 * ratio[n]) if ("baseline", v) in ms and n in ratio else None
                  for v in variants]
        out.append((f"80% target: {n} at most", "", *(x for t in budget for x in (cell(t), ""))))
    header = ("part", "MFLOPs", *(x for v in variants for x in (f"{v} ms", "GFLOP/s")))
    return ("\n## Where MMEN's batch-1 time goes\n\nEach part timed alone (compiled alone under a compiled "
            "variant), interleaved with the cases above; median ms, and GFLOP/s = MFLOPs (paper convention, "
            "counted on the eager model) / time. The main gate runs on every sample, so its time is a floor under "
            "both routes. With the baseline's latency B and a FLOP ratio R, a route reaches 80% of R only if it "
            "takes at most B / (0.8 R) (the last rows): only if it runs at 80% of the baseline's GFLOP/s.\n\n"
            + markdown_table(header, out, "lr" + "r" * 2 * len(variants)))


def _routes(net: torch.nn.Module, mixed: MixedBatch) -> torch.Tensor:
    with torch.inference_mode():
        return net.forward_aux(mixed.cams, mixed.lidar)["route"]


def _call(net: torch.nn.Module, cams: torch.Tensor, lidar: torch.Tensor,
          route: torch.Tensor | None = None) -> Callable[[], object]:
    if route is None:
        return lambda: net(cams, lidar)
    return lambda: net.forward_aux(cams, lidar, route=route)


# --- measuring -------------------------------------------------------------------------------
def measure(cases: list[Case], threads: int, rounds: int, min_run_time: float, warmup: int,
            log: Callable[[str], None] = print) -> None:
    """Warm every case up, then time all cases once per round (interleaved), in inference mode."""
    torch.set_num_threads(threads)
    with torch.inference_mode():
        for c in cases:
            for _ in range(warmup if c.batch == 1 else max(1, warmup // 5)):
                c.fn()
        for r in range(rounds):
            # Rotate the order each round so no case always follows the same neighbour.
            order = cases[r % len(cases):] + cases[: r % len(cases)]
            for c in order:
                t = benchmark.Timer("fn()", globals={"fn": c.fn}, num_threads=threads)
                c.times.append(t.blocked_autorange(min_run_time=min_run_time).median)
            log(f"bench: round {r + 1}/{rounds} done")


def result_rows(cases: list[Case], baseline_mflops: float, threads: int) -> list[dict[str, object]]:
    base = {(c.batch, c.variant): statistics.median(c.times) for c in cases if c.network == "baseline"}
    rows = []
    for c in cases:
        med = statistics.median(c.times)
        q = statistics.quantiles(c.times, n=4) if len(c.times) > 1 else [med, med, med]
        speedup = base[(c.batch, c.variant)] / med if (c.batch, c.variant) in base else float("nan")
        flop_ratio = baseline_mflops / c.mflops
        rows.append({
            "network": c.network, "route": c.route, "batch": c.batch, "median_ms": round(1e3 * med, 4),
            "throughput_sps": round(c.batch / med, 2), "speedup_vs_baseline": round(speedup, 4),
            "flop_ratio_vs_baseline": round(flop_ratio, 4), "variant": c.variant,
            "pct_of_flop_ratio": round(100 * speedup / flop_ratio, 1), "iqr_ms": round(1e3 * (q[2] - q[0]), 4),
            "rounds": len(c.times), "threads": threads, "mflops": c.mflops,
        })
    return rows


# --- outputs -----------------------------------------------------------------------------------
def rows_csv(cols: tuple[str, ...] | list[str], rows: list[dict[str, object]]) -> str:
    """CSV text of dict rows in column order, values as they are (a missing key is an empty cell)."""
    return "\n".join([",".join(cols)] + [",".join(str(r.get(c, "")) for c in cols) for r in rows]) + "\n"


def write_bench(rows: list[dict[str, object]], out_dir: Path, mixed_source: str, threads: int,
                load: str, training_md: str = "") -> tuple[Path, Path]:
    cols = COLUMNS + EXTRA_COLUMNS
    csv_path, md_path = out_dir / "bench.csv", out_dir / "bench.md"
    atomic_write_text(csv_path, rows_csv(cols, rows))
    parts = [
        "# Inference benchmark (fp32, CPU)\n\n"
        f"torch {torch.__version__}, {threads} threads, inference mode; median of per-round medians "
        "(torch.utils.benchmark blocked_autorange, cases interleaved in rounds after a warm-up).\n"
        "`speedup` = baseline median_ms / this median_ms at the same batch and variant; `FLOP ratio` = "
        "baseline MFLOPs / this row's MFLOPs (paper convention, counted on the eager model; `mixed`: "
        "weighted by the routes taken); `% of FLOP ratio` = speedup / FLOP ratio.\n"
        f"`eager`: the networks as written; `optimized`: `optimize_for_inference` (BatchNorm folded, strided "
        f"1x1 convs sampled before conversion, per-camera extractors as grouped convs, conv + ReLU as one oneDNN "
        f"call with prepacked weights), applied to every network. Other sections (`--ablation`, batch 1): "
        f"each rewrite added in turn, and the ones the default leaves off.\n"
        f"Mixed batch: {mixed_source}.\nLoad while measuring (1-min load average, before / after): {load}.\n"
    ]
    for variant in dict.fromkeys(r["variant"] for r in rows):
        sel = [r for r in rows if r["variant"] == variant]
        parts.append(f"\n## {variant}\n\n" + markdown_table(
            ("network", "route", "batch", "median ms", "IQR ms", "samples/s", "speed-up", "FLOP ratio",
             "% of FLOP ratio"),
            [(r["network"], r["route"], r["batch"], f"{r['median_ms']:.3f}", f"{r['iqr_ms']:.3f}",
              f"{r['throughput_sps']:.1f}", f"{r['speedup_vs_baseline']:.2f}x", f"{r['flop_ratio_vs_baseline']:.2f}x",
              f"{r['pct_of_flop_ratio']:.0f}%") for r in sel],
            "llrrrrrrr"))
    parts.append(best_of_variants(rows))
    atomic_write_text(md_path, "".join(parts) + training_md)
    return csv_path, md_path


def best_of_variants(rows: list[dict[str, object]]) -> str:
    """Each row at its fastest variant against the fastest baseline, per batch: what a robot would deploy."""
    best: dict[tuple[object, object, object], dict[str, object]] = {}
    for r in rows:
        key = (r["network"], r["route"], r["batch"])
        if key not in best or float(r["median_ms"]) < float(best[key]["median_ms"]):  # type: ignore[arg-type]
            best[key] = r
    if len({r["variant"] for r in rows}) < 2:
        return ""
    out = []
    for (net, route, b), r in best.items():
        base = best.get(("baseline", "-", b))
        if base is None:
            continue
        speedup = float(base["median_ms"]) / float(r["median_ms"])  # type: ignore[arg-type]
        ratio = float(r["flop_ratio_vs_baseline"])  # type: ignore[arg-type]
        out.append((net, route, b, r["variant"], f"{float(r['median_ms']):.3f}", f"{speedup:.2f}x", f"{ratio:.2f}x",
                    f"{100 * speedup / ratio:.0f}%"))
    return ("\n## Each network at its fastest variant\n\nThe fastest variant of every row (the sections above), "
            "against the fastest baseline at the same batch; batch 1 has every variant, batch 256 eager and "
            "optimized only.\n\n" + markdown_table(
                ("network", "route", "batch", "fastest variant", "median ms", "speed-up", "FLOP ratio",
                 "% of FLOP ratio"), out, "llrlrrrr"))


def log_bench(rows: list[dict[str, object]], stages: dict[str, str], params: dict[str, object],
              artifacts: tuple[Path, ...], uri: str | None = None) -> list[str]:
    """One MLflow run per (row, variant), with its metrics at every batch."""
    ids = []
    groups: dict[tuple[str, str, str], list[dict[str, object]]] = {}
    for r in rows:
        groups.setdefault((str(r["network"]), str(r["route"]), str(r["variant"])), []).append(r)
    for (network, route, variant), sel in groups.items():
        metrics = {}
        for r in sel:
            for k in ("median_ms", "throughput_sps", "speedup_vs_baseline", "flop_ratio_vs_baseline",
                      "pct_of_flop_ratio", "iqr_ms"):
                metrics[f"{k}_b{r['batch']}"] = float(r[k])  # type: ignore[arg-type]
        name = f"bench-{network}" + (f"-{route}" if network == "mmen" else "") + f"-{variant}"
        ids.append(tracking.log_finished_run(
            tracking.BENCH_EXPERIMENT, name, tracking.run_tags("bench", stages[network], network),
            params={**params, "route": route, "variant": variant,
                    "inference_options": VARIANTS[variant].label() if VARIANTS[variant] else "-"},
            metrics=metrics, artifacts=artifacts, uri=uri,
        ))
    return ids


def log_training(rows: list[dict[str, object]], params: dict[str, object], artifacts: tuple[Path, ...],
                 uri: str | None = None) -> str:
    """One MLflow run for the training half: samples/s and data-path cost per (stage, precision, source)."""
    metrics = {}
    for r in rows:
        key = f"{r['stage']}_{'bf16' if 'bf16' in str(r['precision']) else 'fp32'}_{r['source']}"
        for k in ("samples_per_s", "data_path_overhead_pct", "train_gflops", "matmul_peak_gflops"):
            if k in r and not (k == "data_path_overhead_pct" and r["source"] == "memory"):
                metrics[f"{key}_{k}"] = float(r[k])  # type: ignore[arg-type]
    return tracking.log_finished_run(tracking.BENCH_EXPERIMENT, "bench-training",
                                     tracking.run_tags("bench", "end_to_end", "baseline"), params=params,
                                     metrics=metrics, artifacts=artifacts, uri=uri)


def _load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def run_bench(out_dir: Path, *, batches: tuple[int, ...] = (1, 256), threads: int = 2, rounds: int = 5,
              min_run_time: float = 0.5, warmup: int = 10, ablation: bool = False, profile: str | None = None,
              log: bool = True, uri: str | None = None, mflops: dict[str, float] | None = None,
              training: bool = True) -> list[dict[str, object]]:
    """Measure, write ``bench.csv`` / ``bench.md`` under ``out_dir``, log to MLflow; returns the rows.

    ``mflops`` (per Table III row, paper convention) defaults to counting with fvcore on the eager
    models; tests pass known counts to skip the tracing.
    """
    from mmx_bench import flops

    if log:
        tracking.check_tracking_uri(uri)
    torch.set_num_threads(threads)
    torch._logging.set_logs(dynamo=logging.ERROR)  # the compiled variant's expected graph breaks at MMEN's routing
    if mflops is None:
        mflops = {str(r["network"]): float(r["mflops"]) for r in flops.flops_rows()}  # type: ignore[arg-type]
    stages = {row.id: spec.stage for row, spec in flop_rows()} | {"mmen": "s3"}
    mixed, mixed_net = mixed_batch(max(batches), profile)
    variants = ("eager", "optimized") + (tuple(v for v in VARIANTS if v not in ("eager", "optimized"))
                                          if ablation else ())
    cases = build_cases(batches, variants, mixed, mixed_net, mflops)
    parts = [c for v in PART_VARIANTS if v in variants for c in mmen_part_cases(v)] if 1 in batches else []
    cases += parts
    load_before = _load()
    print(f"bench: {len(cases)} cases, {rounds} rounds, {threads} threads (load {load_before})", flush=True)
    measure(cases, threads, rounds, min_run_time, warmup)
    rows = result_rows(cases[: len(cases) - len(parts)], mflops["baseline"], threads)
    train_rows, training_md, artifacts = [], "", []
    if training:
        from mmx_bench import bench_train

        train_rows, training_md = bench_train.run_training_bench(threads, baseline_mflops=mflops["baseline"],
                                                                 quick=min_run_time < 0.1)
        cols = list(dict.fromkeys(k for r in train_rows for k in r))
        train_csv = out_dir / "bench_train.csv"
        atomic_write_text(train_csv, rows_csv(cols, train_rows))
        artifacts.append(train_csv)
    csv_path, md_path = write_bench(rows, out_dir, mixed.source, threads, f"{load_before} / {_load()}",
                                    (parts_markdown(parts, rows) if parts else "") + training_md)
    print(md_path.read_text())
    if log:
        params = {"threads": threads, "rounds": rounds, "min_run_time_s": min_run_time, "warmup": warmup,
                  "batches": " ".join(map(str, batches)), "torch": torch.__version__, "dtype": "float32",
                  "mixed_batch": mixed.source[:250]}
        log_bench(rows, stages, params, (csv_path, md_path, *artifacts), uri)
        if train_rows:
            log_training(train_rows, params, (md_path, *artifacts), uri)
        print(f"logged to experiment {tracking.BENCH_EXPERIMENT} at {uri or tracking.tracking_uri()}")
    print(f"wrote {csv_path} and {md_path}")
    return rows


def main(args: argparse.Namespace) -> list[dict[str, object]]:
    """``mmx-bench bench`` (the command line parses the arguments; this module does not import it)."""
    batches = tuple(int(b) for b in args.batches.split())
    rounds, min_run_time, warmup = args.rounds, args.min_run_time, 10
    if args.quick:
        batches, rounds, min_run_time, warmup = (1, 8), 1, 0.01, 1
    return run_bench(Path(args.out) if args.out else results_root(), batches=batches, threads=args.threads,
                     rounds=rounds, min_run_time=min_run_time, warmup=warmup, ablation=args.ablation,
                     profile=args.profile, log=not args.no_mlflow, training=not args.no_training)
