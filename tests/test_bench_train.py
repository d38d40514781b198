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
    assert base["matmul_peak_gflops"] > 0 and base["train_mflops_per_sample"] == pytest.approx(615.0)
    s3 = by[("s3", "32-true" + cl, "memory")]
    per_route = bench_train.s3_training_mflops()
    lo, hi = sorted(per_route.values())
    assert lo <= s3["train_mflops_per_sample"] <= hi  # a mix of its two routes' costs
    assert s3["train_gflops"] == pytest.approx(s3["train_mflops_per_sample"] * s3["samples_per_s"] / 1e3, rel=0.01)
    assert "Simulator:" in md and "Data path cost" in md and "| s3 |" in md


def test_s3_trains_its_gates_forward_only_and_the_chosen_expert_three_times() -> None:
    from mmx_bench.sensors import CENTER_CAM, LIDAR_INDEX

    mflops = bench_train.s3_training_mflops()
    # Table III's routes (paper convention, 35.7 and 58.2 MFLOPs) with everything but the gates counted 3 x;
    # the main gate costs about 7.5 MFLOPs and G^L about 2 (forward only)
    assert set(mflops) == {LIDAR_INDEX, CENTER_CAM}
    assert 35.7 * 2 < mflops[LIDAR_INDEX] < 35.7 * 3 and 58.2 * 2 < mflops[CENTER_CAM] < 58.2 * 3


def test_matmul_peak_is_a_rate() -> None:
    g = bench_train.matmul_gflops(__import__("torch").float32, threads=1, n=256, min_run_time=0.05)
    assert math.isfinite(g) and g > 0.1
