"""``make bench``'s outputs: ``bench.csv`` / ``bench.md`` (with the targets), ``bench_batch.png``, MLflow runs."""

from __future__ import annotations

import statistics
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, SupportsFloat, SupportsIndex, SupportsInt

import torch

from mmx_bench import tracking
from mmx_bench.io import as_is, atomic_write_bytes, atomic_write_text, csv_text, fmt, markdown_table

if TYPE_CHECKING:
    from mmx_bench.bench.timing import Timing

COLUMNS = ("network", "route", "batch", "median_ms", "throughput_sps", "speedup_vs_baseline",
           "flop_ratio_vs_baseline")
EXTRA_COLUMNS = ("variant", "pct_of_flop_ratio", "iqr_ms", "rounds", "threads")
ROUTE_ROWS = ("mmen_lidar", "mmen_camera")  # the routes the targets are set for
TARGET_BATCH1, TARGET_LARGE, LARGE_BATCH = 60.0, 80.0, 16  # % of the FLOP ratio: at batch 1 (fastest variant), >= 16


def _float(row: Mapping[str, object], key: str) -> float:
    """``float(row[key])``, for the numbers of a result row (a ``dict[str, object]``, or text read back)."""
    v = row[key]
    if not isinstance(v, str | SupportsFloat | SupportsIndex):
        raise TypeError(f"{key}: expected a number, got {type(v).__name__} {v!r}")
    return float(v)


def _int(row: Mapping[str, object], key: str) -> int:
    """``int(row[key])``, for the counts of a result row (the batch size)."""
    v = row[key]
    if not isinstance(v, str | SupportsInt | SupportsIndex):
        raise TypeError(f"{key}: expected an integer, got {type(v).__name__} {v!r}")
    return int(v)


def rows_csv(cols: tuple[str, ...] | list[str], rows: list[dict[str, object]]) -> str:
    """CSV text of dict rows in column order, values as they are (a missing key is an empty cell)."""
    return csv_text(cols, ([r.get(c) for c in cols] for r in rows), as_is)


def write_bench(rows: list[dict[str, object]], out_dir: Path, mixed_source: str, threads: int,
                load: str, extra_md: str = "") -> tuple[Path, Path]:
    cols = COLUMNS + EXTRA_COLUMNS
    csv_path, md_path = out_dir / "bench.csv", out_dir / "bench.md"
    parts = [
        "# Inference benchmark (fp32, CPU)\n\n"
        f"torch {torch.__version__}, {threads} threads, inference mode; median of per-round medians "
        "(torch.utils.benchmark blocked_autorange, timings interleaved in rounds after a warm-up).\n"
        "`speedup` = baseline median_ms / this median_ms at the same batch and variant; `FLOP ratio` = "
        "baseline MFLOPs / this row's MFLOPs (paper convention, counted on the eager model; `mixed`: "
        "weighted by the routes taken); `% of FLOP ratio` = speedup / FLOP ratio.\n"
        "`eager`: the networks as written; `optimized`: `optimize_for_inference` (BatchNorm folded, strided "
        "1x1 convs sampled before conversion, per-camera extractors as grouped convs, conv + ReLU as one oneDNN "
        "call with prepacked weights), applied to every network; `onnxruntime`: each network exported to ONNX "
        f"(`mmx_bench.deploy`, checked equal to eager within 1e-4) on ONNX Runtime "
        f"{_ort_version()}'s CPU execution provider with {threads} intra-op threads, MMEN routed in Python "
        "between its parts' sessions. The baseline and MMEN's routes are timed at every batch size, the other "
        "networks at the smallest and largest. Other sections (`--ablation`, batch 1): each rewrite added in "
        "turn, and the ones the default leaves off.\n"
        f"Mixed batch: {mixed_source}.\nLoad while measuring (1-min load average, before / after): {load}.\n",
        targets_markdown(rows),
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
    atomic_write_text(csv_path, rows_csv(cols, rows))
    atomic_write_text(md_path, "".join(parts) + extra_md)
    return csv_path, md_path


def _ort_version() -> str:
    try:
        import onnxruntime

        return onnxruntime.__version__
    except ImportError:
        return "(not installed)"


def targets_markdown(rows: list[dict[str, object]]) -> str:
    """The two speed targets for MMEN's routes, each check with its numbers and a verdict.

    At batch 1, on the route's fastest variant: speed-up over the baseline (same variant) >= 60% of the
    FLOP ratio. At every batch >= 16, on every variant: >= 80%.
    """
    routes = [r for r in rows if r["network"] in ROUTE_ROWS]
    if not routes:
        return ""
    out = []
    for net in ROUTE_ROWS:
        b1 = [r for r in routes if r["network"] == net and r["batch"] == 1]
        if b1:
            best = min(b1, key=lambda r: _float(r, "median_ms"))
            pct = _float(best, "pct_of_flop_ratio")
            out.append((net, "batch 1, fastest variant", str(best["variant"]), f"{pct:.0f}%",
                        f">= {TARGET_BATCH1:.0f}%", "met" if pct >= TARGET_BATCH1 else "missed"))
        large = [r for r in routes if r["network"] == net and _int(r, "batch") >= LARGE_BATCH]
        for variant in dict.fromkeys(r["variant"] for r in large):
            sel = [r for r in large if r["variant"] == variant]
            worst = min(sel, key=lambda r: _float(r, "pct_of_flop_ratio"))
            pct = _float(worst, "pct_of_flop_ratio")
            out.append((net, f"every batch >= {LARGE_BATCH} (worst: {worst['batch']})", str(variant), f"{pct:.0f}%",
                        f">= {TARGET_LARGE:.0f}%", "met" if pct >= TARGET_LARGE else "missed"))
    return ("\n## Targets\n\nEach of MMEN's routes against its FLOP ratio: the speed-up over the baseline (same "
            "batch, same variant) as a percentage of the baseline's MFLOPs / the route's.\n\n"
            + markdown_table(("route", "check", "variant", "% of FLOP ratio", "target", "verdict"), out, "lllrrl"))


def batch_figure(rows: list[dict[str, object]], path: Path) -> Path | None:
    """``bench_batch.png``: speed-up over the baseline vs batch size, a panel per MMEN route, a line per variant,
    the FLOP ratio (and 80% of it) as horizontal lines. None if fewer than two batch sizes were timed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("mmen_lidar", "lidar"), ("mmen_camera", "camera"), ("mmen", "mixed")]
    if len({r["batch"] for r in rows}) < 2:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), sharey=True)
    for ax, (net, route) in zip(axes, panels, strict=True):
        sel = [r for r in rows if r["network"] == net and r["route"] == route]
        for variant in dict.fromkeys(r["variant"] for r in sel):
            pts = sorted((_int(r, "batch"), _float(r, "speedup_vs_baseline"))
                         for r in sel if r["variant"] == variant)
            ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=str(variant))
        if sel:
            ratio = statistics.median(_float(r, "flop_ratio_vs_baseline") for r in sel)
            ax.axhline(ratio, color="k", ls="--", lw=1, label="FLOP ratio")
            ax.axhline(TARGET_LARGE / 100 * ratio, color="k", ls=":", lw=1, label=f"{TARGET_LARGE:.0f}% of it")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("batch size")
        ax.set_title(f"MMEN routed to {route}" if route != "mixed" else "MMEN, mixed routes")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("speed-up over the baseline")
    drawn = [ax for ax in axes if ax.get_legend_handles_labels()[0]]
    if drawn:
        drawn[0].legend(fontsize=8)
    fig.tight_layout()
    with tempfile.NamedTemporaryFile(suffix=".png") as f:
        fig.savefig(f.name, dpi=110)
        atomic_write_bytes(path, Path(f.name).read_bytes())
    plt.close(fig)
    return path


def best_of_variants(rows: list[dict[str, object]]) -> str:
    """Each row at its fastest variant against the fastest baseline, per batch: what a robot would deploy."""
    best: dict[tuple[object, object, object], dict[str, object]] = {}
    for r in rows:
        key = (r["network"], r["route"], r["batch"])
        if key not in best or _float(r, "median_ms") < _float(best[key], "median_ms"):
            best[key] = r
    if len({r["variant"] for r in rows}) < 2:
        return ""
    out = []
    for (net, route, b), r in best.items():
        base = best.get(("baseline", "-", b))
        if base is None:
            continue
        speedup = _float(base, "median_ms") / _float(r, "median_ms")
        ratio = _float(r, "flop_ratio_vs_baseline")
        out.append((net, route, b, r["variant"], f"{_float(r, 'median_ms'):.3f}", f"{speedup:.2f}x", f"{ratio:.2f}x",
                    f"{100 * speedup / ratio:.0f}%"))
    return ("\n## Each network at its fastest variant\n\nThe fastest variant of every row (the sections above), "
            "against the fastest baseline at the same batch (the ablation variants are timed at batch 1 only)."
            "\n\n" + markdown_table(
                ("network", "route", "batch", "fastest variant", "median ms", "speed-up", "FLOP ratio",
                 "% of FLOP ratio"), out, "llrlrrrr"))


def log_bench(rows: list[dict[str, object]], stages: dict[str, str], params: dict[str, object],
              artifacts: tuple[Path, ...], exported: tuple[Path, ...] = (), uri: str | None = None,
              options: dict[str, str] | None = None) -> list[str]:
    """One MLflow run per (row, variant), with its metrics at every batch; an onnxruntime run also holds the
    ONNX files it ran (``<network>.onnx``, or MMEN's parts)."""
    ids = []
    groups: dict[tuple[str, str, str], list[dict[str, object]]] = {}
    for r in rows:
        groups.setdefault((str(r["network"]), str(r["route"]), str(r["variant"])), []).append(r)
    for (network, route, variant), sel in groups.items():
        metrics = {}
        for r in sel:
            for k in ("median_ms", "throughput_sps", "speedup_vs_baseline", "flop_ratio_vs_baseline",
                      "pct_of_flop_ratio", "iqr_ms"):
                metrics[f"{k}_b{r['batch']}"] = _float(r, k)
        name = f"bench-{network}" + (f"-{route}" if network == "mmen" else "") + f"-{variant}"
        spec = "mmen" if network.startswith("mmen") else network
        onnx = tuple(p for p in exported if p.name.split(".")[0] in (spec, f"{spec}-trained")) \
            if variant == "onnxruntime" else ()
        ids.append(tracking.log_finished_run(
            tracking.BENCH_EXPERIMENT, name, tracking.run_tags("bench", stages[network], network),
            params={**params, "route": route, "variant": variant,
                    "inference_options": (options or {}).get(variant, "-")},
            metrics=metrics, artifacts=artifacts + onnx, uri=uri,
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
                metrics[f"{key}_{k}"] = _float(r, k)
    return tracking.log_finished_run(tracking.BENCH_EXPERIMENT, "bench-training",
                                     tracking.run_tags("bench", "end_to_end", "baseline"), params=params,
                                     metrics=metrics, artifacts=artifacts, uri=uri)


def parts_markdown(timings: list[Timing], rows: list[dict[str, object]]) -> str:
    variants = list(dict.fromkeys(c.variant for c in timings))
    ms = {(c.network, c.variant): 1e3 * statistics.median(c.times) for c in timings}
    # The whole routes at batch 1, from the result rows: latency per (row, variant), MFLOPs and FLOP ratio per row.
    b1 = [r for r in rows if r["batch"] == 1]
    ms |= {(str(r["network"]), str(r["variant"])): _float(r, "median_ms") for r in b1}
    mflops = {c.network: c.mflops for c in timings} | {str(r["network"]): _float(r, "mflops") for r in b1}
    ratio = {str(r["network"]): _float(r, "flop_ratio_vs_baseline") for r in b1}

    def cell(x: float | None, digits: int = 3) -> str:
        return fmt(x, f".{digits}f", "")

    def line(label: str, name: str) -> tuple[str, ...]:
        out = [label, cell(mflops[name], 2)]
        for v in variants:
            t = ms.get((name, v))
            out += [cell(t), cell(mflops[name] / t if t else None, 0)]  # MFLOP per ms = GFLOP/s
        return tuple(out)

    out = [line(c.network, c.network) for c in timings if c.variant == variants[0]]
    out += [line(f"whole route: {n}", n) for n in ("mmen_lidar", "mmen_camera", "baseline") if n in mflops]
    for n in ("mmen_lidar", "mmen_camera"):
        share = TARGET_LARGE / 100
        budget = [ms[("baseline", v)] / (share * ratio[n]) if ("baseline", v) in ms and n in ratio else None
                  for v in variants]
        out.append((f"80% target: {n} at most", "", *(x for t in budget for x in (cell(t), ""))))
    header = ("part", "MFLOPs", *(x for v in variants for x in (f"{v} ms", "GFLOP/s")))
    return ("\n## Where MMEN's batch-1 time goes\n\nEach part timed alone, interleaved with the timings above; "
            "median ms, and GFLOP/s = MFLOPs (paper convention, counted on the eager model) / time. The main gate "
            "runs on every sample, so its time is a floor under both routes. With the baseline's latency B and a "
            "FLOP ratio R, a route reaches 80% of R only if it takes at most B / (0.8 R) (the last rows): only if "
            "it runs at 80% of the baseline's GFLOP/s.\n\n"
            + markdown_table(header, out, "lr" + "r" * 2 * len(variants)))


