"""Table III FLOPs: within 2% of the paper, and fvcore's paper convention equals torch's FlopCounterMode."""

import csv

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from mmx_bench import flops, tracking
from mmx_bench.flops import CountedRow
from mmx_bench.nets import flop_rows

ROWS = flop_rows()
PAPER_ROWS = [(r, s) for r, s in ROWS if r.paper_mflops is not None]


@pytest.fixture(scope="module")
def counted() -> list[CountedRow]:
    return flops.counted_rows()


def test_the_papers_nine_rows_in_its_order_then_the_rows_beyond_it(counted: list[CountedRow]) -> None:
    assert [r.network for r in counted] == [
        "lidar_only", "single_camera", "three_cameras", "baseline", "netgated", "sensor_dropout",
        "lidar_gating", "mmen_lidar", "mmen_camera", "mmen_top2_lidar_camera", "mmen_top2_cameras",
    ]
    assert [r.paper_mflops is None for r in counted] == [False] * 9 + [True] * 2
    assert all((r.rel_err is None) == (r.paper_mflops is None) and r.row.id == r.network for r in counted)


@pytest.mark.parametrize("i", range(len(PAPER_ROWS)), ids=[r.id for r, _ in PAPER_ROWS])
def test_within_two_percent_of_the_paper(counted: list[CountedRow], i: int) -> None:
    rel_err = counted[i].rel_err
    assert counted[i].network == PAPER_ROWS[i][0].id and rel_err is not None and abs(rel_err) <= 0.02


@pytest.mark.parametrize(("row", "spec"), ROWS, ids=[r.id for r, _ in ROWS])
def test_paper_convention_equals_flop_counter_mode(row, spec) -> None:
    module = flops.row_module(row, spec)
    fc = flops.count_flops(module)
    with FlopCounterMode(display=False) as mode, torch.no_grad():
        module(*flops.example_inputs())
    # FlopCounterMode counts 2 per multiply-accumulate of conv and matmul, like the paper.
    assert fc.paper == pytest.approx(mode.get_total_flops(), rel=1e-9)
    assert fc.fvcore > fc.paper / 2  # fvcore adds BatchNorm on top of the MACs


def test_mmen_routes_cost_the_gate_plus_one_branch() -> None:
    by_id = {r.id: (r, s) for r, s in ROWS}
    paper = {k: flops.count_flops(flops.row_module(*by_id[k])).paper for k in by_id}
    # The main gate (3 camera gate extractors + its LiDAR gate extractor) is in both routes.
    assert paper["mmen_lidar"] - paper["lidar_gating"] == pytest.approx(paper["mmen_camera"] - paper["single_camera"],
                                                                         rel=0.01)
    assert paper["baseline"] / paper["mmen_lidar"] > 5.5 and paper["baseline"] / paper["mmen_camera"] > 3.4
    # Top-2 runs one camera expert more than MMEN's route (single_camera: a camera expert and a tiny head).
    assert paper["mmen_top2_lidar_camera"] == pytest.approx(paper["mmen_lidar"] + paper["single_camera"], rel=0.01)
    assert paper["mmen_top2_cameras"] == pytest.approx(paper["mmen_camera"] + paper["single_camera"], rel=0.01)


def test_flops_writes_tables_and_logs_runs(tmp_path, monkeypatch, counted) -> None:
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    csv_path, md_path = flops.write_flops(counted, tmp_path)
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(flops.COLUMNS) and len(rows) == len(ROWS)
    for r in rows[:9]:
        assert float(r["rel_err"]) == pytest.approx(float(r["mflops"]) / float(r["paper_mflops"]) - 1, abs=1e-5)
    assert all(r["paper_mflops"] == r["rel_err"] == "" and float(r["mflops"]) > 0 for r in rows[9:])
    md = md_path.read_text()
    assert "| mmen_lidar | Ours, chosen sensor LiDAR | 35.71 |" in md
    assert "| mmen_top2_cameras | Ours top-2 (beyond the paper), two cameras | - |" in md

    flops.log_flops(counted, uri=uri)
    c = tracking.client(uri)
    runs = c.search_runs([c.get_experiment_by_name("mmx-flops").experiment_id], max_results=50)
    assert len(runs) == len(ROWS) and all(r.info.status == "FINISHED" for r in runs)
    by_net = {r.data.tags["mmx.network"]: r for r in runs}
    lidar = by_net["mmen_lidar"]
    assert lidar.data.tags["mmx.kind"] == "flops" and lidar.data.tags["mmx.stage"] == "s3"
    assert by_net["lidar_gating"].data.tags["mmx.stage"] == "s13"
    assert {"mmx.profile", "mmx.seed", "mmx.dataset", "mlflow.source.git.commit"} <= set(lidar.data.tags)
    assert lidar.data.metrics["flops_paper"] == pytest.approx(counted[7].mflops * 1e6, rel=1e-6)
    assert lidar.data.metrics["params"] > 0 and lidar.data.metrics["flops_fvcore"] > 0
