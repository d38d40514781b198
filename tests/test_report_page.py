"""make report: one self-contained HTML page of every report and figure, logged as a report run."""

from __future__ import annotations

import base64
import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from mmx_bench import tracking
from mmx_bench.report import page
from mmx_bench.report.tables import IncompleteTable, RunIndex, load_runs
from mmx_bench.robust.corruptions import digest

FINGERPRINT = "d" * 64
TABLE2_MD = "# Table II (`make table2`)\n\nProvenance line.\n\n| Case | MSE |\n| :---: | ---: |\n| (1) | 0.036 |\n"


def _results(tmp_path: Path) -> Path:
    out = tmp_path / "results" / "tiny"
    (out / "figures").mkdir(parents=True)
    (out / "table2.md").write_text(TABLE2_MD)
    (out / "drive.md").write_text("# Drive (`make drive`)\n\n| network | autonomy |\n| --- | --- |\n| mmen | 0.9 |\n")
    (tmp_path / "results" / "flops.md").write_text("# FLOPs\n\n| row | MFLOPs |\n| --- | --- |\n| BL | 205 |\n")
    for name in ("fig5_lidar_gating.png", "robustness.png"):
        (out / "figures" / name).write_bytes(b"\x89PNG\r\n\x1a\n" + name.encode() * 40)
    return out


def _dataset(tmp_path: Path) -> SimpleNamespace:
    frames = {"train": 240, "val": 24, "test": 40}
    return SimpleNamespace(fingerprint=FINGERPRINT, frames=frames, path=tmp_path / "data" / "tiny")


def _runs() -> list[SimpleNamespace]:
    return [SimpleNamespace(data=SimpleNamespace(tags={"mmx.kind": kind, "mmx.seed": str(seed),
                                                       "mlflow.source.git.commit": commit}))
            for kind, seed, commit in (("train", 0, "abc123"), ("train", 1, "abc123"), ("robustness", 1,
                                                                                       "0123456789abcdef-dirty"))]


def test_the_page_holds_every_table_and_figure_it_has_and_names_the_rest(tmp_path: Path) -> None:
    out = _results(tmp_path)
    html, missing = page.page_html(_runs(), out, "tiny", _dataset(tmp_path))
    for section in ("table2", "drive", "flops", "figures"):
        assert f'<section id="{section}">' in html
    assert html.count("<table>") == 3 and ">0.036</td>" in html
    # every picture is inside the file: data URIs that decode to the figure's own bytes, no outside address
    sources = re.findall(r'src="([^"]*)"', html)
    assert len(sources) == 2 and all(s.startswith("data:image/png;base64,") for s in sources)
    assert base64.b64decode(sources[0].split(",", 1)[1]) == (out / "figures/fig5_lidar_gating.png").read_bytes()
    assert not re.search(r'(src|href)="(https?:|//|file:)', html)
    assert all(h.startswith("#") for h in re.findall(r'href="([^"]*)"', html))
    assert "table1" in missing and "claims" in missing and "table2" not in missing
    # each missing section by the target that writes it
    assert {"diagnose", "table-ablations", "table-precision", "bench"} <= set(missing) and "diagnosis" not in missing
    assert "<code>make table1</code>" in html and "<code>make table-ablations</code>" in html
    assert FINGERPRINT in html and ("frames: train 240, val 24, test 40), seeds 0, 1; "
                                    "3 MLflow runs of kinds robustness, train from commit(s) 0123456789ab-dirty, "
                                    "abc123") in html


def test_the_report_is_logged_as_a_report_run_and_refuses_an_empty_store(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.setenv("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    out, ds = _results(tmp_path), _dataset(tmp_path)
    with pytest.raises(IncompleteTable, match="no finished runs"):
        page.report_page(RunIndex(profile="tiny"), out, "tiny", ds)
    tags = tracking.run_tags("train", "s3", "mmen", "tiny", 0, FINGERPRINT)
    tracking.log_finished_run("mmx-tiny", "s3", tags, metrics={"test_mse_avg": 0.036})
    # the same network and seed measured under the present corruptions: the page counts both runs
    tracking.log_finished_run("mmx-tiny", "r", tags | {"mmx.kind": "robustness", "mmx.robustness": digest()})
    idx = load_runs("tiny", "tiny", FINGERPRINT)
    assert page.report_page(idx, out, "tiny", ds) == [out / "report.html"]
    c = tracking.client()
    (run,) = tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'report'")
    assert run.data.tags["mmx.dataset"] == FINGERPRINT and run.data.tags["mlflow.source.name"] == "mmx-bench report"
    assert run.data.params["not_built"].split()[:2] == ["table1", "table3"]
    assert "2 MLflow runs of kinds robustness, train" in (out / "report.html").read_text()
    assert [a.path for a in c.list_artifacts(run.info.run_id)] == ["report.html"]
    inputs = c.get_run(run.info.run_id).inputs.dataset_inputs
    assert [i.dataset.digest for i in inputs] == [FINGERPRINT[:tracking.DIGEST_CHARS]]
