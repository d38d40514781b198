"""make bench: every Table III row timed, ratios to baseline, the mixed batch, tables and MLflow runs.

Timings are never asserted (the benchmark shows speed); the tests check what is measured and written.
"""

import csv

import pytest
import torch

from mmx_bench import tracking
from mmx_bench.bench import inference, inputs, report
from mmx_bench.bench.timing import Rounds, Timing
from mmx_bench.nets import create_network, flop_rows
from mmx_bench.sensors import LIDAR_INDEX

# The paper's counts stand in for fvcore's (tested in test_flops.py) to keep this fast; a top-2 pair is
# MMEN's route plus one camera expert (as test_flops.py checks).
MFLOPS = {row.id: row.paper_mflops for row, _ in flop_rows() if row.paper_mflops is not None}
MFLOPS |= {"mmen_top2_lidar_camera": MFLOPS["mmen_lidar"] + MFLOPS["single_camera"],
           "mmen_top2_cameras": MFLOPS["mmen_camera"] + MFLOPS["single_camera"]}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict[str, object]], object, str]:
    out = tmp_path_factory.mktemp("bench")
    uri = f"sqlite:///{out}/mlflow.db"
    mp = pytest.MonkeyPatch()
    mp.setenv("MMX_RUNS_DIR", str(out / "no-runs"))  # no checkpoint: the forced mix
    rows = inference.run_bench(out, batches=(1, 4), how=Rounds(rounds=2, min_run_time=1e-4, warmup=1, quick=True),
                               uri=uri, mflops=MFLOPS, training=False, onnx=False)
    mp.undo()
    return rows, out, uri


def test_every_table3_row_at_each_batch_in_both_variants_plus_the_mixed_batch(quick_run) -> None:
    rows, _, _ = quick_run
    got = {(r["network"], r["route"], r["batch"], r["variant"]) for r in rows}
    for variant in ("eager", "optimized"):
        for row, _ in flop_rows():
            route = row.key or "-"
            assert {(row.id, route, 1, variant), (row.id, route, 4, variant)} <= got
        assert ("mmen", "mixed", 4, variant) in got and ("mmen", "mixed", 1, variant) not in got
    assert len(rows) == 2 * (2 * len(flop_rows()) + 1)


def test_ratios_are_taken_against_baseline_at_the_same_batch_and_variant(quick_run) -> None:
    rows, _, _ = quick_run
    base = {(r["batch"], r["variant"]): r for r in rows if r["network"] == "baseline"}
    for r in rows:
        b = base[(r["batch"], r["variant"])]
        # Both sides are rounded in the table (4 decimals for times and ratios, 2 for samples/s).
        assert r["speedup_vs_baseline"] == pytest.approx(b["median_ms"] / r["median_ms"], rel=1e-3, abs=1e-3)
        assert r["throughput_sps"] == pytest.approx(1e3 * r["batch"] / r["median_ms"], rel=1e-3, abs=0.01)
        assert r["rounds"] == 2 and r["threads"] == 2
    lidar = next(r for r in rows if r["network"] == "mmen_lidar")
    assert lidar["flop_ratio_vs_baseline"] == pytest.approx(204.69 / 35.71, rel=1e-3)
    # The forced mix is the paper's: 80% LiDAR, 20% cameras.
    mixed = next(r for r in rows if r["route"] == "mixed")
    assert mixed["flop_ratio_vs_baseline"] == pytest.approx(204.69 / (0.75 * 35.71 + 0.25 * 58.15), rel=1e-3)


def test_tables_have_the_design_columns_first_and_say_where_the_mix_came_from(quick_run) -> None:
    rows, out, _ = quick_run
    with open(out / "bench.csv") as f:
        read = list(csv.DictReader(f))
    assert tuple(read[0])[: len(report.COLUMNS)] == report.COLUMNS
    assert len(read) == len(rows)
    md = (out / "bench.md").read_text()
    assert "## eager" in md and "## optimized" in md
    assert "no trained MMEN: random inputs, routes forced to the paper's mix" in md
    parts = md[md.index("## Where MMEN's batch-1 time goes"):]
    for part in ("| main gate (every sample) |", "| G^L |", "| LiDAR expert (on the crop) |", "| camera expert",
                 "| whole route: mmen_lidar |", "| whole route: baseline |"):
        assert part in parts


def test_runs_are_logged_to_the_bench_experiment_with_the_design_tags(quick_run) -> None:
    rows, _, uri = quick_run
    c = tracking.client(uri)
    runs = c.search_runs([c.get_experiment_by_name(tracking.BENCH_EXPERIMENT).experiment_id], max_results=100)
    assert len(runs) == 2 * (len(flop_rows()) + 1) and all(r.info.status == "FINISHED" for r in runs)
    by = {(r.data.tags["mmx.network"], r.data.params["variant"]): r for r in runs}
    lidar = by[("mmen_lidar", "optimized")]
    assert lidar.data.tags["mmx.kind"] == "bench" and lidar.data.tags["mmx.stage"] == "s3"
    assert {"mmx.profile", "mmx.seed", "mmx.dataset", "mlflow.source.git.commit"} <= set(lidar.data.tags)
    want = next(r for r in rows if r["network"] == "mmen_lidar" and r["variant"] == "optimized" and r["batch"] == 1)
    assert lidar.data.metrics["median_ms_b1"] == pytest.approx(want["median_ms"])
    assert by[("mmen", "eager")].data.params["route"] == "mixed"


def test_paper_route_mix_is_lidar_when_lidar_is_on_and_a_camera_in_case_2() -> None:
    case, route = inputs.paper_route_mix(20)
    assert ((case == 2) == (route != LIDAR_INDEX)).all()
    assert route[case == 2].tolist() == [0, 1, 2, 0]  # the three cameras in turn
    assert inputs.route_fractions(route) == (0.8, pytest.approx(0.2))


def test_mixed_batch_uses_a_trained_gate_when_it_mixes_and_forces_the_mix_when_it_does_not(
        tmp_path, monkeypatch, tiny_dataset) -> None:
    monkeypatch.setenv("MMX_RUNS_DIR", str(tmp_path / "runs"))
    monkeypatch.setenv("MMX_DATA_DIR", str(tiny_dataset.parent))
    prof = tiny_dataset.name
    (tmp_path / "runs" / prof / "seed0").mkdir(parents=True)
    net = create_network("mmen")
    with torch.no_grad():
        net.main_gate.fc.weight.zero_()
        net.main_gate.fc.bias.copy_(torch.tensor([0.0, 5.0, 0.0, 0.0]))  # always the center camera
    from mmx_bench.data.format import open_dataset
    from mmx_bench.train.checkpoints import arch_id, save_final

    s3 = tmp_path / "runs" / prof / "seed0" / "s3.pt"
    save_final(s3, net, {"dataset": "another dataset", "arch": arch_id(net), "network": "mmen"})
    mixed, _ = inputs.mixed_batch(10, prof)  # a stale file is refused, as by every stage, and not used
    assert mixed.source.startswith("no trained MMEN")
    save_final(s3, net, {"dataset": open_dataset(tiny_dataset).fingerprint, "arch": arch_id(net), "network": "mmen"})
    mixed, _ = inputs.mixed_batch(10, prof)
    assert mixed.route is not None and mixed.route.unique().numel() > 1 and "routes forced" in mixed.source
    assert mixed.cams.dtype == torch.uint8 and mixed.lidar.dtype == torch.float32 and len(mixed.lidar) == 10
    # Case 2 (sample 1, 6) has its whole LiDAR off, as at evaluation.
    assert (mixed.lidar[1] == 0).all() and (mixed.lidar[6] == 0).all()

    # A gate that mixes (here: LiDAR unless the LiDAR is off, as the paper's) is used as it is.
    real = torch.tensor([1 if i % 5 == 1 else LIDAR_INDEX for i in range(10)])
    monkeypatch.setattr(type(net), "forward_aux", lambda self, cams, lidar, route=None: {"route": real})
    mixed, _ = inputs.mixed_batch(10, prof)
    assert mixed.route is None and mixed.source.startswith("trained MMEN") and "lidar 80%" in mixed.source


def test_the_parts_table_gives_each_route_its_80_percent_budget_and_gflops_per_variant() -> None:
    """Budget = baseline latency / (0.8 x FLOP ratio), per variant; GFLOP/s = MFLOPs / ms."""
    parts = [Timing("main gate (every sample)", "-", 1, v, "s3", lambda: None, 8.0, [t])
             for v, t in (("optimized", 1e-3), ("fast", 4e-4))]
    rows = [{"network": n, "variant": v, "batch": 1, "median_ms": ms, "flop_ratio_vs_baseline": 200.0 / m,
             "mflops": m}
            for n, m, per in (("baseline", 200.0, {"optimized": 4.0, "fast": 2.0}),
                              ("mmen_lidar", 40.0, {"optimized": 2.0, "fast": 1.0}),
                              ("mmen_camera", 80.0, {"optimized": 1.5, "fast": 0.8}))
            for v, ms in per.items()]
    md = report.parts_markdown(parts, rows)
    assert "| part | MFLOPs | optimized ms | GFLOP/s | fast ms | GFLOP/s |" in md
    assert "| main gate (every sample) | 8.00 | 1.000 | 8 | 0.400 | 20 |" in md
    assert "| whole route: baseline | 200.00 | 4.000 | 50 | 2.000 | 100 |" in md
    assert "| 80% target: mmen_lidar at most |  | 1.000 |  | 0.500 |  |" in md  # 4 / (0.8 x 5), 2 / (0.8 x 5)
    assert "| 80% target: mmen_camera at most |  | 2.000 |  | 1.000 |  |" in md


def _route_rows(pcts: dict[tuple[str, str, int], float]) -> list[dict[str, object]]:
    """Rows whose % of FLOP ratio is given; median_ms falls with the percentage so the fastest is the best."""
    return [{"network": n, "route": "lidar" if n == "mmen_lidar" else "camera", "batch": b, "variant": v,
             "pct_of_flop_ratio": p, "median_ms": 100.0 / p, "speedup_vs_baseline": p / 20,
             "flop_ratio_vs_baseline": 5.0} for (n, v, b), p in pcts.items()]


def test_targets_are_judged_at_batch_1_on_the_fastest_variant_and_at_large_batches_on_every_variant() -> None:
    rows = _route_rows({("mmen_lidar", "eager", 1): 40.0, ("mmen_lidar", "onnxruntime", 1): 65.0,
                        ("mmen_lidar", "eager", 16): 85.0, ("mmen_lidar", "eager", 256): 79.0,
                        ("mmen_lidar", "onnxruntime", 16): 90.0, ("mmen_lidar", "eager", 8): 10.0,
                        ("mmen_camera", "eager", 1): 59.0, ("mmen_camera", "eager", 32): 81.0})
    md = report.targets_markdown(rows)
    assert "| mmen_lidar | batch 1, fastest variant | onnxruntime | 65% | >= 60% | met |" in md
    # batch 8 is below the large-batch range; the worst of 16 and 256 decides
    assert "| mmen_lidar | every batch >= 16 (worst: 256) | eager | 79% | >= 80% | missed |" in md
    assert "| mmen_lidar | every batch >= 16 (worst: 16) | onnxruntime | 90% | >= 80% | met |" in md
    assert "| mmen_camera | batch 1, fastest variant | eager | 59% | >= 60% | missed |" in md
    assert report.targets_markdown([{"network": "baseline"}]) == ""


def test_the_batch_figure_is_drawn_when_there_is_a_curve(tmp_path) -> None:
    rows = _route_rows({("mmen_lidar", "eager", b): 50.0 + b for b in (1, 2, 4)})
    path = report.batch_figure(rows, tmp_path / "bench_batch.png")
    assert path is not None and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report.batch_figure(rows[:1], tmp_path / "one.png") is None
