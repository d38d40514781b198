"""make bench's training half: what it measures and how the data-path cost is derived.

Speeds are never asserted (the benchmark shows them); the test checks the rows' meaning.
"""

import math

import pytest

from mmx_bench.bench import training as bench_train

pytestmark = pytest.mark.slow


def test_training_rows_cover_each_stage_precision_and_source_and_derive_the_data_path_cost() -> None:
    rows, md = bench_train.run_training_bench(threads=1, quick=True, baseline_mflops=205.0)
    got = {(r["stage"], r["precision"], r["source"]) for r in rows}
    cl = " + channels_last"
    assert got == {("baseline", "32-true" + cl, "memory"), ("baseline", "32-true" + cl, "loader"),
                   ("baseline", "bf16-mixed" + cl, "memory"), ("s3", "32-true" + cl, "memory"),
                   ("s3", "32-true" + cl, "loader")}
    by = {(r["stage"], r["precision"], r["source"]): r for r in rows}
    for r in rows:
        assert r["samples_per_s"] > 0 and r["masking_ms_per_batch"] > 0
        mem = by[(r["stage"], r["precision"], "memory")]["samples_per_s"]
        assert r["data_path_overhead_pct"] == pytest.approx(100 * (mem / r["samples_per_s"] - 1), abs=0.2)
    base = by[("baseline", "32-true" + cl, "memory")]
    assert base["train_gflops"] == pytest.approx(3 * 205.0e6 * base["samples_per_s"] / 1e9, rel=0.01)
    assert base["matmul_peak_gflops"] > 0 and "train_gflops" not in by[("s3", "32-true" + cl, "memory")]
    assert "Simulator:" in md and "Data path cost" in md and "| s3 |" in md


def test_matmul_peak_is_a_rate() -> None:
    g = bench_train.matmul_gflops(__import__("torch").float32, threads=1, n=256, min_run_time=0.05)
    assert math.isfinite(g) and g > 0.1
