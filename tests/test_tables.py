"""Table statistics and the stage files' generated make rules."""

import math

import numpy as np
import pytest

from mmx_bench.io import as_is, csv_text
from mmx_bench.report.tables import stat
from mmx_bench.train import matrix


def test_stat_mean_std_and_t_interval() -> None:
    s = stat([0.02, 0.03, 0.04])
    assert s.mean == pytest.approx(0.03) and s.std == pytest.approx(0.01) and s.n == 3
    assert s.hi - s.mean == pytest.approx(4.303 * 0.01 / math.sqrt(3))
    one = stat([0.5])
    assert one.n == 1 and math.isnan(one.std) and one.cell() == "0.500"
    assert stat([]).cell() == "missing"


def test_the_one_csv_writer_formats_numbers_once_and_quotes_what_needs_it() -> None:
    rows = [["lidar_only", 3, 0.123456789, math.nan, np.float32(0.25), None, np.int64(7)],
            ["a, b", True, 1e-7, 2.0, np.float64(1 / 3), "say \"hi\"", "line\nbreak"]]
    text = csv_text(["network", "n", "x", "y", "z", "note", "k"], rows)
    assert text.splitlines()[:2] == ["network,n,x,y,z,note,k", "lidar_only,3,0.123457,,0.25,,7"]
    # a comma, a quote or a line break is quoted, so the file reads back as written
    import csv
    import io
    back = list(csv.reader(io.StringIO(text)))
    assert back[2] == ["a, b", "True", "1e-07", "2", "0.333333", 'say "hi"', "line\nbreak"]
    # results rounded where they were measured are written as they are
    assert csv_text(["ms", "iqr"], [[368.3414, None]], as_is) == "ms,iqr\n368.3414,\n"


def test_matrix_rules_are_in_sync_with_the_stage_files() -> None:
    assert matrix.MATRIX_MK.read_text() == matrix.rules(), "run `make matrix-rules` and commit experiments/matrix.mk"


def test_s3_needs_s13_s21_case2_and_s22() -> None:
    rules = matrix.rules()
    assert "$(RUNS)/seed%/s3.pt: $(RUNS)/seed%/s13.pt $(RUNS)/seed%/s21_case2.pt $(RUNS)/seed%/s22.pt" in rules


class FakeRun:
    """Just enough of an MLflow run for the table builders."""

    def __init__(self, network: str, seed: int, metrics: dict[str, float]) -> None:
        from types import SimpleNamespace

        tags = {"mmx.network": network, "mmx.seed": str(seed), "mlflow.source.git.commit": "abc123"}
        self.data = SimpleNamespace(metrics=metrics, tags=tags)


def three_seed_index():
    from mmx_bench.report.tables import TABLE2_NETWORKS, RunIndex

    idx = RunIndex()
    for s in (0, 1, 2):
        for k, net in enumerate(TABLE2_NETWORKS):
            m = {f"test_mse_case{c}": 0.02 + 0.01 * k + 0.001 * s + 0.0001 * c for c in range(1, 6)}
            m["test_mse_avg"] = sum(m.values()) / 5
            idx.runs[(net, s)] = FakeRun(net, s, m)
    return idx


def test_table2_with_three_seeds_reports_mean_std_interval_and_paired_differences(tmp_path) -> None:
    import csv

    from mmx_bench.report import tables

    tables.table2(three_seed_index(), tmp_path, "cpu", "fp")
    rows = {(r["case"], r["network"]): r for r in csv.DictReader(open(tmp_path / "table2.csv"))}
    r = rows[("1", "mmen")]
    assert float(r["mse_mean"]) == pytest.approx(0.0211) and float(r["mse_std"]) == pytest.approx(0.001)
    assert float(r["ci95_low"]) == pytest.approx(0.0211 - 4.303 * 0.001 / math.sqrt(3), rel=1e-4)
    assert r["n_seeds"] == "3"
    md = (tmp_path / "table2.md").read_text()
    assert "0.021 ± 0.001 / 0.031 ± 0.001 / 0.041 ± 0.001 / 0.051 ± 0.001" in md
    # MMEN is 0.01 better than BL on every seed: the paired difference is exact, its interval is a point.
    assert "| Ours - BL | 1 | -0.0100 | [-0.0100, -0.0100] | 3 |" in md


def test_the_provenance_line_names_a_network_with_fewer_seeds(tmp_path) -> None:
    from mmx_bench.report import tables

    idx = three_seed_index()
    assert "; seeds 0, 1, 2; regenerate" in tables.provenance(idx, "cpu", "fp")  # every network has all three
    del idx.runs[("mmen", 1)]  # a stage of seed 1 that has not finished: its mean is over two seeds
    idx.runs[("s21_case3", 0)] = idx.runs[("mmen", 0)]  # a stage Table II does not read: not named
    tables.table2(idx, tmp_path, "cpu", "fp")
    assert "seeds 0, 1, 2 (fewer for: mmen 0, 2); regenerate" in (tmp_path / "table2.md").read_text()


def test_the_provenance_line_keeps_the_mark_of_a_run_from_a_changed_tree() -> None:
    from mmx_bench.report import tables

    idx = three_seed_index()
    assert "from MLflow runs of commit(s) abc123; " in tables.provenance(idx, "cpu", "fp")
    idx.runs[("mmen", 1)].data.tags["mlflow.source.git.commit"] = "0123456789abcdef-dirty"
    # the same mark the report page shows: a table never hides that one of its runs ran uncommitted code
    assert "commit(s) 0123456789ab-dirty, abc123; " in tables.provenance(idx, "cpu", "fp")


def test_table1_and_table3_missing_cells_name_what_is_missing(tmp_path) -> None:
    from mmx_bench.report import tables

    idx = three_seed_index()
    with pytest.raises(tables.IncompleteTable, match="main_gate/case1"):
        tables.table1(idx, tmp_path, "cpu", "fp")
    with pytest.raises(tables.IncompleteTable, match="lidar_only"):
        tables.table3(idx, tmp_path, "cpu", "fp")
    assert "missing" in (tmp_path / "table3.md").read_text()


def test_walltime_lists_every_finished_stage_by_its_recorded_time(tmp_path) -> None:
    from types import SimpleNamespace

    from mmx_bench.report.tables import RunIndex, walltime

    def run(net: str, kind: str = "train", **metrics: float) -> SimpleNamespace:
        return SimpleNamespace(data=SimpleNamespace(metrics=metrics, params={}, tags={
            "mmx.kind": kind, "mmx.stage": net, "mlflow.source.git.commit": "abc"}))

    runs = {("mmen", 0): run("mmen", wall_time_s=600.0), ("lidar_gating", 1): run("lidar_gating", wall_time_s=300.0),
            ("s11_noreg", 0): run("s11_noreg", "ablation", wall_time_s=120.0),
            ("baseline", 0): run("baseline")}  # no wall time recorded: no row
    walltime(RunIndex(runs), tmp_path, "cpu", "f" * 64)
    md = (tmp_path / "walltime.md").read_text()
    assert "Totals: train 15.0 min, ablation 2.0 min of stage time" in md
    rows = [line for line in md.splitlines() if line.startswith("| ") and "minutes" not in line][1:]  # no rule
    assert rows == ["| mmen | mmen | train | 0 | 10.0 | 67% |",
                    "| lidar_gating | lidar_gating | train | 1 | 5.0 | 33% |",
                    "| s11_noreg | s11_noreg | ablation | 0 | 2.0 | 100% |"]


def test_precision_check_judges_the_difference_against_fp32s_seed_spread(tmp_path) -> None:
    from types import SimpleNamespace

    from mmx_bench.report.precision import precision_table
    from mmx_bench.report.tables import RunIndex

    def run(avg: float | None, precision: str = "32-true") -> SimpleNamespace:
        metrics = {f"test_mse_case{c}": 0.05 for c in range(1, 6)} | {"wall_time_s": 100.0}
        metrics |= {} if avg is None else {"test_mse_avg": avg}
        return SimpleNamespace(data=SimpleNamespace(metrics=metrics, params={"train.precision": precision},
                                                    tags={"mlflow.source.git.commit": "abc"}))

    def verdict(fast: list[float | None], fp32: list[float | None]) -> str:
        idx = RunIndex({**{("baseline", s): run(v, "bf16-mixed") for s, v in enumerate(fast)},
                        **{("baseline_fp32", s): run(v) for s, v in enumerate(fp32)}})
        precision_table(idx, tmp_path, "cpu", "f" * 16)
        return (tmp_path / "precision.md").read_text().rsplit("Average test MSE: ", 1)[1].split(". Stage")[0]

    # a steady offset of 0.001 (its interval excludes 0) is far inside fp32's seed std of 0.01: kept
    assert "**within seed noise**" in verdict([0.051, 0.061, 0.071], [0.05, 0.06, 0.07])
    assert "**outside seed noise**" in verdict([0.08, 0.09, 0.10], [0.05, 0.06, 0.07])
    assert "interval" not in verdict([0.08, 0.09, 0.10], [0.05, 0.06, 0.07]).split("**")[-1]  # resolved: excludes 0
    # outside fp32's (two-seed) spread, yet the paired interval includes zero: said, not hidden behind the rule
    assert verdict([0.07, 0.05], [0.05, 0.051]).endswith("the difference itself is not resolved")
    # seeds whose runs lack the metric do not count: one seed left, nothing to judge (not "outside")
    assert "not resolved" in verdict([0.05, None, None], [0.05, 0.06, 0.07])


def test_load_runs_filters_before_it_picks_the_newest_run(monkeypatch) -> None:
    # a newer run of other drive settings must not hide the older run of the present ones
    from types import SimpleNamespace

    from mmx_bench import tracking
    from mmx_bench.report.tables import load_runs

    def run(digest: str) -> SimpleNamespace:
        return SimpleNamespace(data=SimpleNamespace(tags={"mmx.kind": "drive", "mmx.network": "mmen", "mmx.seed": "0",
                                                          "mmx.schedule": "mixed", "mmx.drive": digest}))

    newest_first = [run("stale"), run("current")]
    monkeypatch.setattr(tracking, "client", lambda uri=None: None)
    monkeypatch.setattr(tracking, "find_runs", lambda c, experiment, flt: newest_first)
    idx = load_runs("tiny", "tiny", "f" * 64, kinds=("drive",),
                    keep=lambda r: r.data.tags["mmx.drive"] == "current")
    assert idx.runs[("mmen@mixed", 0)].data.tags["mmx.drive"] == "current"
    assert load_runs("tiny", "tiny", "f" * 64, kinds=("drive",)).runs[("mmen@mixed", 0)] is newest_first[0]
