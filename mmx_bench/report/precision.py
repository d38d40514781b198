"""Is the profile's fast precision safe? ``baseline`` (profile precision) against ``baseline_fp32``.

The same network, data and seeds, trained and evaluated once in the profile's precision and
layout (the cpu profile: fp32 + channels_last; the paper profile: bf16 autocast + channels_last)
and once in fp32 with the contiguous layout. The fast setting is kept when the paired difference
of test MSE lies within the seed-to-seed spread of fp32 itself. ``make table-precision`` writes ``precision.{csv,md}``.
"""

from __future__ import annotations

import math
from pathlib import Path

from mmx_bench.io import csv_text, markdown_table, write_all
from mmx_bench.report import verdicts
from mmx_bench.report.tables import IncompleteTable, RunIndex, provenance
from mmx_bench.sensors import FAILURE_CASES

FAST, REFERENCE = "baseline", "baseline_fp32"


def precision_table(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    seeds = sorted(set(idx.seeds(FAST)) & set(idx.seeds(REFERENCE)))
    if not seeds:
        raise IncompleteTable(f"table-precision needs runs of {FAST} and {REFERENCE} with a seed in common")
    fast_prec = idx.runs[(FAST, seeds[0])].data.params.get("train.precision", "?")
    keys = [*(f"test_mse_case{c}" for c in FAILURE_CASES), "test_mse_avg", "wall_time_s"]
    rows, md_rows = [], []
    for key in keys:
        p = verdicts.paired(idx.by_seed(FAST, key), idx.by_seed(REFERENCE, key))
        sa, sb, d = p.a, p.b, p.diff
        rows.append([key, sa.mean, sa.std, sb.mean, sb.std, d.mean, d.lo, d.hi, p.seeds])
        interval = "" if math.isnan(d.lo) else f"[{d.lo:+.4f}, {d.hi:+.4f}]"
        md_rows.append((key, sa.cell(4), sb.cell(4), f"{d.mean:+.4f}", interval))
    avg = next(r for r in rows if r[0] == "test_mse_avg")
    wall = next(r for r in rows if r[0] == "wall_time_s")
    diff, ref_std, lo, hi, n = avg[5], avg[4], avg[6], avg[7], avg[8]
    if n < 2 or math.isnan(diff) or math.isnan(ref_std):  # the seeds that have the metric on both sides
        verdict = (f"{n} seed(s) with `test_mse_avg` on both sides: no seed noise to compare with, not resolved; "
                   "run with SEEDS=\"0 1 2\"")
    else:  # the rule of the module docstring: the difference against fp32's own seed spread
        within = abs(diff) <= ref_std
        verdict = (f"paired difference {diff:+.4f} (95% interval [{lo:+.4f}, {hi:+.4f}]) against fp32's seed "
                   f"std {ref_std:.4f} ({n} seeds): **{'within' if within else 'outside'} seed noise**")
        if not within and lo <= 0 <= hi:  # a spread of few seeds is itself noisy: say what the interval says too
            verdict += ", but the interval includes zero, so the difference itself is not resolved"
    md = ("# Precision check: the profile's precision against fp32 (`make table-precision`)\n\n"
          + provenance(idx, profile_tag, fingerprint)
          + f"\n`{FAST}` trains and evaluates in `{fast_prec}` (the profile's setting), `{REFERENCE}` in "
            f"`32-true` with the contiguous layout; same data, seeds {', '.join(map(str, seeds))}. "
            f"Differences are paired by seed (fast minus fp32).\n\n"
          + markdown_table(("metric", f"{FAST} ({fast_prec})", f"{REFERENCE}", "mean diff.", "95% interval"),
                           md_rows, "lrrrr")
          + f"\nAverage test MSE: {verdict}. Stage wall time (training + evaluation, as recorded, beside "
            f"whatever else ran; `make bench` measures speed): {wall[1]:.0f} s against fp32's {wall[3]:.0f} s, "
            f"a ratio fp32 / profile of {wall[3] / wall[1]:.2f}.\n")
    paths = [out / "precision.csv", out / "precision.md"]
    csv_doc = csv_text(["metric", "fast_mean", "fast_std", "fp32_mean", "fp32_std", "diff_mean",
                        "diff_ci95_low", "diff_ci95_high", "n_seeds"], rows)
    write_all(dict(zip(paths, (csv_doc, md), strict=True)))  # all or none
    return paths
