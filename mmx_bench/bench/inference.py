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
:func:`mmx_bench.flops.flops_rows`, which counts on the eager model.
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cache, partial
from pathlib import Path

import numpy as np
import torch
from torch.utils import benchmark

from mmx_bench import tracking
from mmx_bench.bench import report
from mmx_bench.config import data_root, results_root, runs_root
from mmx_bench.io import atomic_write_text
from mmx_bench.nets import create_network, flop_rows
from mmx_bench.nets.inference import InferenceOptions, optimize_for_inference
from mmx_bench.sensors import CAMS_SHAPE, LIDAR, LIDAR_SHAPE, N_CAMS, SENSOR_NAMES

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
    "fold_bn+presample+group+compile": InferenceOptions(onednn=False, compile=True),
    "fold_bn+presample+group+compile+cpp_wrapper": InferenceOptions(onednn=False, compile=True, cpp_wrapper=True),
}
# The variants MMEN's batch-1 time is split into parts for: the default, and (--ablation) the fastest.
PART_VARIANTS = ("optimized", "fold_bn+presample+group+compile+cpp_wrapper")
ABLATION_ROWS = ("baseline", "mmen_lidar", "mmen_camera")
CURVE_ROWS = ABLATION_ROWS  # timed at every batch size of the curve (and MMEN's mixed batch)
CURVE_BATCHES = (1, 2, 4, 8, 16, 32, 64, 128, 256)
ONNX_TOLERANCE = 1e-4  # largest |steering| difference allowed between an exported graph and its eager network
CAMERA_ROUTE = 1  # the center camera, as flops.py counts mmen_camera


@dataclass
class Timing:
    """One thing to time: a Table III row (or an MMEN part) at one batch size under one variant."""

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


# --- what to time ---------------------------------------------------------------------------------
def build_timings(batches: tuple[int, ...], variants: tuple[str, ...], mixed: MixedBatch, mixed_net: torch.nn.Module,
                  mflops: dict[str, float], ablation_rows: tuple[str, ...] = ABLATION_ROWS,
                  onnx: OnnxRunners | None = None, rows: tuple[str, ...] | None = None) -> list[Timing]:
    """Every (row, batch, variant) to time: ``CURVE_ROWS`` at every batch, the other rows at the smallest and
    largest, ablation variants only ``ablation_rows`` at batch 1; ``rows`` (Table III row ids) keeps only those
    and the baseline. The ``onnxruntime`` variant runs ``onnx``."""
    ends = (min(batches), max(batches))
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
            for b in batches:
                if (not main and b != 1) or (row.id not in CURVE_ROWS and b not in ends):
                    continue
                cams, lidar = random_batch(b)
                route = None if row.route is None else torch.full((b,), row.route, dtype=torch.long)
                fn = runners.call(spec.id, cams, lidar, route)
                label = "-" if row.route is None else ("lidar" if row.route == LIDAR else "camera")
                timings.append(Timing(row.id, label, b, variant, spec.stage, fn, mflops[row.id]))
        if main and max(batches) > 1:
            # The mixed batch: not at batch 1 (there every sample takes one route).
            route = mixed.route if mixed.route is not None else _routes(mixed_net, mixed)
            lid, cam = route_fractions(route)
            m = lid * mflops["mmen_lidar"] + cam * mflops["mmen_camera"]
            for b in batches:
                if b == 1:
                    continue
                idx = torch.arange(b) % len(mixed.lidar)
                cams, lidar = mixed.cams[idx].contiguous(), mixed.lidar[idx].contiguous()
                forced = mixed.route[idx] if mixed.route is not None else None
                timings.append(Timing("mmen", "mixed", b, variant, "s3",
                                      runners.call("mmen", cams, lidar, forced, trained=True), m))
    return timings


class TorchRunners:
    """The networks as written or rewritten (``opts``), one instance per network id; MMEN's mixed batch runs
    the (trained) ``mixed_net``."""

    def __init__(self, opts: InferenceOptions | None, mixed_net: torch.nn.Module) -> None:
        self.prepare = (lambda m: m.eval()) if opts is None else (lambda m: optimize_for_inference(m, opts))
        self.nets: dict[str, torch.nn.Module] = {}
        self.trained = self.prepare(mixed_net)

    def call(self, network: str, cams: torch.Tensor, lidar: torch.Tensor, route: torch.Tensor | None,
             trained: bool = False) -> Callable[[], object]:
        if trained:
            net = self.trained
        else:
            net = self.nets.get(network) or self.nets.setdefault(network, self.prepare(create_network(network)))
        return _call(net, cams, lidar, route)


class OnnxRunners:
    """The networks exported to ``folder`` and run on ONNX Runtime (2 intra-op threads unless set otherwise).

    Each export is checked against its eager network on a random batch before it is timed: a graph whose
    steering differs by more than ``ONNX_TOLERANCE`` is refused, so a wrong export never shows up as fast.
    """

    def __init__(self, folder: Path, mixed_net: torch.nn.Module, threads: int | None = None) -> None:
        self.folder, self.threads = folder, threads or torch.get_num_threads()
        self.runners: dict[str, object] = {}
        self.trained = self._export("mmen-trained", mixed_net.eval())

    def _export(self, name: str, net: torch.nn.Module) -> object:
        from mmx_bench import deploy

        print(f"bench: exporting {name} to ONNX", flush=True)
        paths = deploy.export_network(net, self.folder, name)
        runner = deploy.OrtMMEN(paths, self.threads) if len(paths) > 1 else deploy.OrtNetwork(paths[name], self.threads)
        check_export(name, net, runner)
        return runner

    def call(self, network: str, cams: torch.Tensor, lidar: torch.Tensor, route: torch.Tensor | None,
             trained: bool = False) -> Callable[[], object]:
        if trained or network == "mmen":  # a route costs the same whatever the weights: one export of MMEN
            runner = self.trained
        else:
            if network not in self.runners:
                self.runners[network] = self._export(network, create_network(network).eval())
            runner = self.runners[network]
        c, x = cams.numpy(), lidar.numpy()
        if route is None:
            return lambda: runner(c, x)
        r = route.numpy()
        return lambda: runner(c, x, r)


def check_export(name: str, net: torch.nn.Module, runner: object, batch: int = 8) -> float:
    """The largest steering difference between ``runner`` (ONNX Runtime) and ``net`` (eager) on a random batch,
    on every route for MMEN; raises ``RuntimeError`` above ``ONNX_TOLERANCE``."""
    from mmx_bench.deploy import OrtMMEN

    cams, lidar = random_batch(batch, seed=2)
    worst = 0.0
    with torch.inference_mode():
        if isinstance(runner, OrtMMEN):
            routes = [None, *(torch.full((batch,), r, dtype=torch.long) for r in range(len(SENSOR_NAMES)))]
            for route in routes:
                want = net.forward_aux(cams, lidar, route=route)["steer"].numpy()
                got = runner(cams.numpy(), lidar.numpy(), None if route is None else route.numpy())["steer"]
                worst = max(worst, float(abs(got.reshape(-1) - want.reshape(-1)).max()))
        else:
            want = net(cams, lidar).numpy()
            worst = float(abs(runner(cams.numpy(), lidar.numpy()).reshape(-1) - want.reshape(-1)).max())
    if not worst <= ONNX_TOLERANCE:
        raise RuntimeError(f"bench: {name} on ONNX Runtime differs from eager by {worst:.3g} (> {ONNX_TOLERANCE})")
    return worst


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


def mmen_part_timings(variant: str = "optimized") -> list[Timing]:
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
    return [Timing(name, "-", 1, variant, "s3", partial(fn, *args), mflops.get(name, math.nan))
            for name, (fn, args) in mmen_parts(net, wrap).items()]


def _routes(net: torch.nn.Module, mixed: MixedBatch) -> torch.Tensor:
    with torch.inference_mode():
        return net.forward_aux(mixed.cams, mixed.lidar)["route"]


def _call(net: torch.nn.Module, cams: torch.Tensor, lidar: torch.Tensor,
          route: torch.Tensor | None = None) -> Callable[[], object]:
    if route is None:
        return lambda: net(cams, lidar)
    return lambda: net.forward_aux(cams, lidar, route=route)


# --- measuring -------------------------------------------------------------------------------
def measure(timings: list[Timing], threads: int, rounds: int, min_run_time: float, warmup: int,
            log: Callable[[str], None] = print) -> None:
    """Warm every timing up, then time them all once per round (interleaved), in inference mode."""
    torch.set_num_threads(threads)
    with torch.inference_mode():
        for c in timings:
            for _ in range(warmup if c.batch == 1 else max(1, warmup // 5)):
                c.fn()
        for r in range(rounds):
            # Rotate the order each round so no timing always follows the same neighbour.
            order = timings[r % len(timings):] + timings[: r % len(timings)]
            for c in order:
                t = benchmark.Timer("fn()", globals={"fn": c.fn}, num_threads=threads)
                c.times.append(t.blocked_autorange(min_run_time=min_run_time).median)
            log(f"bench: round {r + 1}/{rounds} done")


def result_rows(timings: list[Timing], baseline_mflops: float, threads: int) -> list[dict[str, object]]:
    base = {(c.batch, c.variant): statistics.median(c.times) for c in timings if c.network == "baseline"}
    rows = []
    for c in timings:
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


def _load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def onnx_part_timings(runners: OnnxRunners) -> list[Timing]:
    """MMEN's exported parts at batch 1 on ONNX Runtime, named as :func:`mmen_parts` names them (each route's
    graph includes the head, a 517 -> 64 -> 1 MLP)."""
    mmen = runners.trained
    cams, lidar = (t.numpy() for t in random_batch(1))
    cam = np.ascontiguousarray(cams[:, CAMERA_ROUTE])
    mflops = part_mflops()
    fns = {"main gate (every sample)": partial(mmen.gate.run, None, {"cams": cams, "lidar": lidar}),
           "G^L + crop + LiDAR expert": partial(mmen.routes[LIDAR].run, None, {"lidar": lidar}),
           "camera expert (center)": partial(mmen.routes[CAMERA_ROUTE].run, None, {"cam": cam})}
    return [Timing(name, "-", 1, ONNXRUNTIME, "s3", fn, mflops.get(name, math.nan)) for name, fn in fns.items()]


def run_bench(out_dir: Path, *, batches: tuple[int, ...] = CURVE_BATCHES, threads: int = 2, rounds: int = 5,
              min_run_time: float = 0.5, warmup: int = 10, ablation: bool = False, profile: str | None = None,
              log: bool = True, uri: str | None = None, mflops: dict[str, float] | None = None,
              training: bool = True, onnx: bool = True, rows: tuple[str, ...] | None = None,
              ) -> list[dict[str, object]]:
    """Measure, write ``bench.csv`` / ``bench.md`` / ``bench_batch.png`` under ``out_dir``, log to MLflow (the
    exported ONNX files as artifacts); returns the rows.

    ``mflops`` (per Table III row, paper convention) defaults to counting with fvcore on the eager
    models; tests pass known counts to skip the tracing. ``onnx=False`` leaves the onnxruntime variant out;
    ``rows`` times only those Table III rows (and the baseline).
    """
    from mmx_bench import flops
    from mmx_bench.bench import training as training_bench

    if log:
        tracking.check_tracking_uri(uri)
    torch.set_num_threads(threads)
    torch._logging.set_logs(dynamo=logging.ERROR)  # the compiled variant's expected graph breaks at MMEN's routing
    if mflops is None:
        mflops = {str(r["network"]): float(r["mflops"]) for r in flops.flops_rows()}  # type: ignore[arg-type]
    stages = {row.id: spec.stage for row, spec in flop_rows()} | {"mmen": "s3"}
    mixed, mixed_net = mixed_batch(max(batches), profile)
    main = MAIN_VARIANTS if onnx else tuple(v for v in MAIN_VARIANTS if v != ONNXRUNTIME)
    variants = main + (tuple(v for v in VARIANTS if v not in MAIN_VARIANTS) if ablation else ())
    with tempfile.TemporaryDirectory(prefix="mmx-onnx-") as onnx_tmp:
        onnx_dir = Path(onnx_tmp)
        runners = OnnxRunners(onnx_dir, mixed_net, threads) if onnx else None
        timings = build_timings(batches, variants, mixed, mixed_net, mflops, onnx=runners, rows=rows)
        parts = [t for v in PART_VARIANTS if v in variants for t in mmen_part_timings(v)] if 1 in batches else []
        if runners is not None and 1 in batches:
            parts += onnx_part_timings(runners)
        timings += parts
        load_before = _load()
        print(f"bench: {len(timings)} timings, {rounds} rounds, {threads} threads (load {load_before})", flush=True)
        measure(timings, threads, rounds, min_run_time, warmup)
        result = result_rows(timings[: len(timings) - len(parts)], mflops["baseline"], threads)
        train_rows, training_md, artifacts = [], "", []
        if training:
            train_rows, training_md = training_bench.run_training_bench(
                threads, baseline_mflops=mflops["baseline"], quick=min_run_time < 0.1)
            train_csv = out_dir / "bench_train.csv"
            atomic_write_text(train_csv, report.rows_csv(list(dict.fromkeys(k for r in train_rows for k in r)),
                                                         train_rows))
            artifacts.append(train_csv)
        figure = report.batch_figure(result, out_dir / "bench_batch.png")
        if figure is not None:
            artifacts.append(figure)
        csv_path, md_path = report.write_bench(result, out_dir, mixed.source, threads, f"{load_before} / {_load()}",
                                               (report.parts_markdown(parts, result) if parts else "") + training_md)
        print(md_path.read_text())
        if log:
            params = {"threads": threads, "rounds": rounds, "min_run_time_s": min_run_time, "warmup": warmup,
                      "batches": " ".join(map(str, batches)), "torch": torch.__version__, "dtype": "float32",
                      "mixed_batch": mixed.source[:250]}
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
    rounds, min_run_time, warmup = args.rounds, args.min_run_time, 10
    if args.quick:
        batches, rounds, min_run_time, warmup = (1, 8), 1, 0.01, 1
    return run_bench(Path(args.out) if args.out else results_root(), batches=batches, threads=args.threads,
                     rounds=rounds, min_run_time=min_run_time, warmup=warmup, ablation=args.ablation,
                     profile=args.profile, log=not args.no_mlflow, training=not args.no_training,
                     onnx=not getattr(args, "no_onnx", False))
