"""End to end on the tiny profile: data -> every stage -> evaluation -> tables and figures, via make.

One matrix is built per test session (module fixture) in temporary folders, with its own
MLflow store; the tests then read what it left behind, the way a user would.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from mmx_bench.config import REPO_ROOT
from mmx_bench.sensors import FAILURE_CASES, WINDOW_NAMES

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path | str | dict]:
    root = tmp_path_factory.mktemp("smoke")
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{root}/mlflow.db", "MMX_RUNS_DIR": str(root / "runs"),
           "MMX_DATA_DIR": str(root / "data"), "MMX_RESULTS_DIR": str(root / "results"), "MMX_THREADS": "1"}
    t0 = time.time()
    proc = subprocess.run(["make", "-j2", "smoke"], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                          timeout=3000)  # a hang guard, not a speed check (a loaded 2-core machine)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # its stage, drive, robustness and table commands ran in the warm server's forks (mmx_bench/warm/)
    assert "warm: serving" in proc.stdout and "warm: running in a fresh process" not in proc.stderr, \
        proc.stderr[-3000:]
    for _ in range(100):  # it stops when the recipe's shell has gone
        if not (root / "runs" / "warm-smoke.sock").exists():
            break
        time.sleep(0.1)
    else:
        raise AssertionError("the warm server outlived make smoke")
    return {"root": root, "env": env, "log": proc.stdout, "seconds": time.time() - t0}


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_table2_has_every_network_and_case(smoke) -> None:
    rows = read_csv(smoke["root"] / "results/tiny/table2.csv")
    assert list(rows[0]) == ["case", "network", "mse_mean", "mse_std", "ci95_low", "ci95_high", "n_seeds"]
    cells = {(r["case"], r["network"]) for r in rows}
    want = {(c, n) for c in [*map(str, FAILURE_CASES), "avg"] for n in ("mmen", "baseline", "netgated",
                                                                       "sensor_dropout", "mmen_top2")}
    assert cells == want
    for r in rows:
        assert 0 <= float(r["mse_mean"]) < 4 and r["n_seeds"] == "1"
    md = (smoke["root"] / "results/tiny/table2.md").read_text()
    assert "Ours/BL/NG/SD" in md and "| Avg. |" in md and "missing" not in md and "Ours top-2" in md
    assert "\\begin{tabular}" in (smoke["root"] / "results/tiny/table2.tex").read_text()


def test_table1_and_table3_are_filled(smoke) -> None:
    t1 = read_csv(smoke["root"] / "results/tiny/table1.csv")
    assert [r["case"] for r in t1] == [str(c) for c in FAILURE_CASES]
    assert all(0 <= float(r["gate_acc_mean"]) <= 100 for r in t1)
    t3 = read_csv(smoke["root"] / "results/tiny/table3.csv")
    assert [r["network"] for r in t3][-4:] == ["mmen_lidar", "mmen_camera", "mmen_top2_lidar_camera",
                                               "mmen_top2_cameras"] and len(t3) == 11
    assert [r["paper_mflops"] for r in t3][-2:] == ["", ""]  # beyond the paper
    mflops = {r["network"]: float(r["mflops"]) for r in t3}
    assert mflops["mmen_top2_lidar_camera"] > mflops["mmen_lidar"]
    assert mflops["mmen_top2_cameras"] > mflops["mmen_camera"]
    assert all(float(r["mflops"]) > 0 and r["mse_mean"] for r in t3)


def test_figures_are_written(smoke) -> None:
    for name in ("fig5_lidar_gating.png", "fig6_sensor_gates.png", "fig7_mmen.png"):
        png = smoke["root"] / "results/tiny/figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_the_report_page_holds_every_report_and_figure_of_the_matrix(smoke) -> None:
    """make report: each Markdown report of results/tiny a section, each figure embedded, nothing outside."""
    import re

    out = smoke["root"] / "results/tiny"
    html = (out / "report.html").read_text()
    for md in out.glob("*.md"):
        assert f'<section id="{md.stem}">' in html, md.name
    sources = re.findall(r'src="([^"]*)"', html)
    assert len(sources) == len(list((out / "figures").glob("*.png"))) >= 9
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert "Not built yet:</strong> <code>make flops</code>, <code>make bench</code>." in html
    from mmx_bench import tracking

    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    (run,) = tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'report'")
    assert [a.path for a in c.list_artifacts(run.info.run_id)] == ["report.html"]


def test_mlflow_holds_every_stage_with_the_design_tags(smoke) -> None:
    from mmx_bench import tracking
    from mmx_bench.config import list_stages

    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    runs = tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'train'")
    nets = {r.data.tags["mmx.network"] for r in runs}
    assert nets == {"s11", "lidar_gate", "lidar_gating", *(f"s21_case{c}" for c in FAILURE_CASES), "main_gate",
                    "mmen", "mmen_top2", "lidar_only", "single_camera", "three_cameras", "baseline", "netgated",
                    "sensor_dropout"}
    assert len(runs) == len(list_stages("matrix")) == 17  # one run per stage, none duplicated
    by = {r.data.tags["mmx.network"]: r for r in runs}
    assert by["mmen"].data.tags["mmx.stage"] == "s3" and by["baseline"].data.tags["mmx.stage"] == "end_to_end"
    for r in runs:  # the runs table's Source and Dataset columns, and a description
        assert r.data.tags["mlflow.source.name"] == "mmx-bench train" and r.data.tags["mlflow.note.content"]
        (inp,) = r.inputs.dataset_inputs
        assert (inp.dataset.name, inp.dataset.digest) == ("tiny", r.data.tags["mmx.dataset"][:36])
        assert {t.key: t.value for t in inp.tags} == {"mlflow.data.context": "train"}
    for r in runs:
        assert {"mmx.profile", "mmx.seed", "mmx.dataset", "mlflow.source.git.commit"} <= set(r.data.tags)
    for r in runs:  # val_mse is the chosen checkpoint's (the best epoch), not the last epoch's
        if "val_mse" in r.data.metrics:
            history = c.get_metric_history(r.info.run_id, "val_mse")
            assert r.data.metrics["val_mse"] == pytest.approx(min(h.value for h in history), abs=1e-7), r.data.tags
    m = by["mmen"].data.metrics
    assert {f"test_mse_case{c}" for c in range(6)} | {"test_mse_avg", "val_mse", "flops_paper", "params"} <= set(m)
    assert {f"select_case{c}_lidar" for c in FAILURE_CASES} <= set(m)
    assert {f"gate_acc_case{c}" for c in FAILURE_CASES} <= set(by["main_gate"].data.metrics)
    assert by["lidar_only"].data.params["train_cases"] == "0"
    assert by["baseline"].data.params["train_cases"] == "1,2,3,4,5"
    arts = {a.path for a in c.list_artifacts(by["mmen"].info.run_id)}
    assert {"predictions_test.csv", "weights.pt", "figures"} <= arts


def test_ablations_and_the_precision_check_are_tabled_from_their_own_runs(smoke) -> None:
    from mmx_bench import tracking
    from mmx_bench.config import list_stages

    out = smoke["root"] / "results/tiny"
    rows = read_csv(out / "ablations.csv")
    assert list(rows[0]) == ["part", "stage", "case", "metric", "mean", "std", "n_seeds"]
    assert {r["part"] for r in rows} == {"s11", "s21", "mmen"}
    assert set(list_stages("ablations")) | {"s11", "mmen"} | {f"s21_case{c}" for c in FAILURE_CASES} \
        == {r["stage"] for r in rows}
    got = {(r["stage"], r["case"], r["metric"]) for r in rows}
    assert {("s11_noentropy", "0", "gate_max"), ("s11_noentropy", "0", "usage_leftmost"),
            ("s21_noreg_case3", "3", "gate_entropy"), ("mmen_e2e", "2", "gate_acc"), ("mmen_e2e", "avg", "test_mse"),
            ("mmen", "2", "gate_acc")} <= got
    md = (out / "ablations.md").read_text()
    assert md.count("\n- ") == 6 and "missing" not in md  # one line per claim, every cell filled
    for name in ("fig8_s11_gates.png", "fig8_s21_gates.png", "fig8_e2e_main_gate.png"):
        assert (out / "figures" / name).read_bytes()[:4] == b"\x89PNG"
    assert [r["metric"] for r in read_csv(out / "precision.csv")][-2:] == ["test_mse_avg", "wall_time_s"]
    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    runs = tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'ablation'")
    by = {r.data.tags["mmx.network"]: r for r in runs}
    assert set(by) == set(list_stages("ablations")) | set(list_stages("checks")) and len(runs) == len(by)
    assert all(r.data.tags["mmx.stage"] == n for n, r in by.items())
    assert {"gate_max_case0", "gate_entropy_case0", "usage_case0_leftmost"} <= set(by["s11_noreg"].data.metrics)
    e2e = by["mmen_e2e"].data.metrics
    assert {f"gate_acc_case{c}" for c in FAILURE_CASES} | {"test_mse_avg", "select_case2_lidar"} <= set(e2e)
    assert by["baseline_fp32"].data.params["cfg.precision"] == "32-true"
    wall = read_csv(out / "walltime.csv")  # every stage run, matrix and ablations, with its wall time
    n_diagnosis = len(list_stages("diagnosis"))
    assert len(wall) == len(list_stages("matrix")) + len(by) + n_diagnosis
    assert all(float(r["wall_time_s"]) > 0 for r in wall)


def test_fitness_diagnosis_and_claims_are_tabled_from_mlflow(smoke) -> None:
    from mmx_bench import tracking
    from mmx_bench.config import list_stages

    out = smoke["root"] / "results/tiny"
    fit = read_csv(out / "fitness.csv")
    assert list(fit[0]) == ["property", "paper", "band_low", "band_high", "measured", "ok", "n_seeds"]
    got = {r["property"]: r for r in fit}
    assert {"single_over_three", "lidar_over_single", "best_window_over_lidar", "histogram_tv",
            "clean_baseline_worst_over_clean", "fewest_frames_per_bin", "schedule_x2_lidar_only"} <= set(got)
    assert all(r["ok"] in ("yes", "no", "n/a") for r in fit)  # every run there; one seed: no spread to judge by
    assert float(got["single_over_three"]["measured"]) > 0 and got["schedule_x2_best_window"]["ok"] == "n/a"
    diag = read_csv(out / "diagnosis.csv")
    assert {r["part"] for r in diag} == {"a", "a_bin", "b", "c", "d", "e", "f"}
    metrics = {(r["network"], r["metric"]) for r in diag if r["n_seeds"] == "1"}
    assert {("windows", "test_mse_window_best"), ("windows", "test_mse_window_chosen"),
            ("teacher_crop", "test_mse_teacher_crop"),
            ("mmen_routes", "test_regret_case2"), ("mmen_routes", "test_lidar_routed_case4"),
            ("s3_lr", "test_mse_case1"), ("s3_bn", "test_mse_case1"), ("mmen", "test_mse_avg")} <= metrics
    claims = read_csv(out / "claims.csv")
    assert list(claims[0]) == ["claim", "paper", "measured", "interval_low", "interval_high", "verdict"]
    assert len(claims) == 11 and {r["verdict"] for r in claims} <= {"holds", "contradicted", "not resolved"}
    assert {"mmen_most_autonomous_mixed", "offline_order_predicts_driving"} <= {r["claim"] for r in claims}
    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    runs = tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'diagnosis'")
    assert {r.data.tags["mmx.network"] for r in runs} == set(list_stages("diagnosis"))
    (w,) = [r for r in runs if r.data.tags["mmx.network"] == "windows"]  # each window from its own best epoch
    mins = [min(h.value for h in c.get_metric_history(w.info.run_id, f"val_mse_window_{n}")) for n in WINDOW_NAMES]
    assert w.data.metrics["val_mse"] == pytest.approx(sum(mins), abs=1e-6)
    # the latest val_mse_window_* is each window's chosen epoch's; the best window is picked by it
    assert [w.data.metrics[f"val_mse_window_{n}"] for n in WINDOW_NAMES] == pytest.approx(mins, abs=1e-6)
    chosen = WINDOW_NAMES[mins.index(min(mins))]
    assert w.data.metrics["test_mse_window_chosen"] == w.data.metrics[f"test_mse_window_{chosen}"]


def test_drive_is_tabled_from_its_runs_with_figures_and_animations(smoke) -> None:
    from mmx_bench import tracking
    from mmx_bench.drive.run import drive_networks
    from mmx_bench.drive.schedules import SCHEDULES

    out = smoke["root"] / "results/tiny"
    rows = read_csv(out / "drive.csv")
    assert list(rows[0]) == ["network", "case", "autonomy_mean", "autonomy_std", "interventions_per_100m",
                             "collisions", "mean_abs_offset_m", "episodes", "n_seeds"]
    assert {(r["network"], r["case"]) for r in rows} == {(n, s) for n in drive_networks() for s in SCHEDULES}
    assert all(0.0 <= float(r["autonomy_mean"]) <= 1.0 and r["n_seeds"] == "1" for r in rows)
    md = (out / "drive.md").read_text()
    assert "MMEN drives with the highest autonomy" in md and "offline test-MSE order" in md
    for name in ("drive_trajectories.png", "drive_mmen_gate.png"):
        assert (out / "figures" / name).stat().st_size > 10_000
    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    runs = tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'drive'")
    assert {(r.data.tags["mmx.network"], r.data.tags["mmx.schedule"]) for r in runs} == {
        (n, f) for n in drive_networks() for f in ("whole", "mixed")}
    for r in runs:  # the test maps' dataset, as the runs table's Dataset column shows it
        assert [(i.dataset.name, i.tags[0].value) for i in r.inputs.dataset_inputs] == [("tiny", "test")]
    by = {(r.data.tags["mmx.network"], r.data.tags["mmx.schedule"]): r for r in runs}
    for r in rows:  # one seed: the table's cells are the runs' metrics
        m = by[(r["network"], "mixed" if r["case"] == "mixed" else "whole")].data.metrics
        assert float(r["autonomy_mean"]) == pytest.approx(m[f"autonomy_mean_{r['case']}"], rel=1e-5)
        assert float(r["episodes"]) == m[f"episodes_{r['case']}"]
    mixed = next(r for r in runs if r.data.tags["mmx.schedule"] == "mixed")
    names = {a.path for a in c.list_artifacts(mixed.info.run_id)}
    assert {"episodes_mixed.npz", f"drive_{mixed.data.tags['mmx.network']}.gif"} <= names


def test_robustness_is_tabled_from_its_runs_for_every_network_corruption_and_severity(smoke) -> None:
    from mmx_bench import tracking
    from mmx_bench.robust.corruptions import CORRUPTIONS, SEVERITIES, digest, sensor
    from mmx_bench.robust.run import robustness_networks

    out = smoke["root"] / "results/tiny"
    rows = read_csv(out / "robustness.csv")
    assert list(rows[0]) == ["network", "corruption", "severity", "mse", "ra", "rra"]
    assert [(r["network"], r["corruption"], r["severity"]) for r in rows] == [
        (n, c, str(s)) for n in robustness_networks() for c in CORRUPTIONS for s in SEVERITIES]
    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    runs = {}
    for r in tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'robustness'"):  # newest first
        runs.setdefault(r.data.tags["mmx.network"], r)
    assert set(runs) == set(robustness_networks()) and {r.data.tags["mmx.robustness"] for r in runs.values()} == {
        digest()}
    for r in rows:  # one seed: the table's cells are the runs' metrics
        m = runs[r["network"]].data.metrics
        assert float(r["mse"]) == pytest.approx(m[f"mse_{r['corruption']}_s{r['severity']}"], rel=1e-5)
        assert float(r["ra"]) == pytest.approx(m["mse_clean"] / float(r["mse"]), rel=1e-4)
        # a network that does not read the degraded sensor predicts exactly as on clean inputs
        blind = {"lidar_only": "camera", "lidar_gating": "camera", "single_camera": "lidar", "three_cameras": "lidar"}
        if blind.get(r["network"]) == sensor(r["corruption"]):
            assert float(r["ra"]) == pytest.approx(1.0, abs=1e-5), r
    assert all(float(r["rra"]) == pytest.approx(0.0, abs=1e-5) for r in rows if r["network"] == "baseline")
    mmen = runs["mmen"].data.metrics
    assert all(sum(mmen[f"select_{c}_s{s}_{x}"] for x in ("left", "center", "right", "lidar")) == pytest.approx(1.0)
               for c in CORRUPTIONS for s in SEVERITIES)
    assert mmen["nonfinite_lidar_nonfinite_s5"] > mmen["nonfinite_lidar_nonfinite_s1"] > 0 == mmen["nonfinite_clean"]
    md = (out / "robustness.md").read_text()
    assert "mRA" in md and "mRRA" in md and "MMEN's routes" in md and "missing" not in md
    assert (out / "figures" / "robustness.png").stat().st_size > 10_000


def test_registered_networks_load_as_mlflow_models(smoke, tmp_path: Path) -> None:
    """make register (in the smoke): every trained steering network has a model; MMEN, BL, NG, SD are
    registered, one version per seed, and load with mlflow.pyfunc as a user would (in three lines)."""
    import mlflow
    import numpy as np

    from mmx_bench import models, tracking
    from mmx_bench.data.format import open_dataset

    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    for r in tracking.find_runs(c, "mmx-tiny", "tags.`mmx.kind` = 'train'"):
        if r.data.tags["mmx.network"] in ("mmen", "baseline", "lidar_only", "sensor_dropout"):
            assert models.MODEL_TAG in r.data.tags, r.data.tags["mmx.network"]
    test = open_dataset(smoke["root"] / "data/tiny").split("test")
    batch = {"cams": np.asarray(test.cams[:3]), "lidar": np.asarray(test.lidar[:3], dtype=np.float32)}
    mlflow.set_tracking_uri(smoke["env"]["MLFLOW_TRACKING_URI"])
    for network in models.REGISTERED:
        (v,) = c.search_model_versions(f"name = 'mmx-tiny-{network}'")
        assert v.tags["mmx.seed"] == "0" and float(v.tags["test_mse_case0"]) > 0
        (tmp_path / network).mkdir()  # without dst_path MLflow downloads into a folder it never removes
        steer = mlflow.pyfunc.load_model(f"models:/mmx-tiny-{network}/{v.version}",
                                         dst_path=str(tmp_path / network)).predict(batch)
        assert steer.shape == (3,) and np.isfinite(steer).all()


def test_a_finished_matrix_is_not_rerun(smoke) -> None:
    proc = subprocess.run(["make", "-n", "matrix", "PROFILE=tiny"], cwd=REPO_ROOT, env=smoke["env"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "mmx_bench train" not in proc.stdout, proc.stdout


def test_tables_are_reproducible_from_mlflow(smoke) -> None:
    path = smoke["root"] / "results/tiny/table2.csv"
    before = path.read_bytes()
    subprocess.run(["make", "table2", "PROFILE=tiny"], cwd=REPO_ROOT, env=smoke["env"], check=True,
                   capture_output=True, timeout=120)
    assert path.read_bytes() == before


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ui_serves_the_runs_metrics_and_artifacts(smoke) -> None:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "mmx_bench", "ui", "--port", str(port)], cwd=REPO_ROOT,
                            env=smoke["env"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # its own group: the server's workers go with it
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 300  # a hang guard: MLflow's server took over 60 s to start on a loaded 2-core machine
        while True:
            try:
                urllib.request.urlopen(f"{base}/health", timeout=2)
                break
            except OSError:
                assert time.time() < deadline and proc.poll() is None, "the UI did not start"
                time.sleep(0.5)

        def api(path: str, body: dict | None = None) -> dict:
            req = urllib.request.Request(f"{base}/api/2.0/mlflow/{path}", method="POST" if body else "GET",
                                         data=json.dumps(body).encode() if body else None,
                                         headers={"Content-Type": "application/json"})
            return json.load(urllib.request.urlopen(req, timeout=10))

        exp = api("experiments/get-by-name?experiment_name=mmx-tiny")["experiment"]
        runs = api("runs/search", {"experiment_ids": [exp["experiment_id"]], "max_results": 100})["runs"]
        from mmx_bench.config import STAGE_DIRS, list_stages
        from mmx_bench.drive.run import drive_networks

        kinds = [next(t["value"] for t in r["data"]["tags"] if t["key"] == "mmx.kind") for r in runs]
        from mmx_bench.robust.run import robustness_networks

        # one run per stage (the matrix, ablations, checks, diagnoses), two per network and seed that drive,
        # one per network and seed measured under the corruptions, and make report's page
        assert kinds.count("drive") == 2 * len(drive_networks())
        assert kinds.count("robustness") == len(robustness_networks()) and kinds.count("report") == 1
        others = kinds.count("drive") + kinds.count("robustness") + kinds.count("report")
        assert len(runs) - others == sum(len(list_stages(w)) for w in STAGE_DIRS)
        mmen = next(r for r in runs if {"key": "mmx.network", "value": "mmen"} in r["data"]["tags"]
                    and {"key": "mmx.kind", "value": "train"} in r["data"]["tags"])
        assert any(m["key"] == "test_mse_avg" for m in mmen["data"]["metrics"])
        files = api(f"artifacts/list?run_id={mmen['info']['run_id']}")["files"]
        assert {"predictions_test.csv", "weights.pt"} <= {f["path"] for f in files}
        # the Dataset and Models columns: the dataset input, and the model that make register logged
        (inp,) = mmen["inputs"]["dataset_inputs"]
        assert inp["dataset"]["name"] == "tiny" and inp["tags"] == [{"key": "mlflow.data.context", "value": "train"}]
        logged = api("logged-models/search", {"experiment_ids": [exp["experiment_id"]], "max_results": 100})["models"]
        assert mmen["info"]["run_id"] in {m["info"]["source_run_id"] for m in logged}
        got = urllib.request.urlopen(f"{base}/get-artifact?path=predictions_test.csv&run_uuid="
                                     f"{mmen['info']['run_id']}", timeout=10).read()
        assert got.startswith(b"index,case,cam_off,steer,pred")
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            out = proc.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:  # a loaded machine: the server's workers may outlive their grace
            os.killpg(proc.pid, signal.SIGKILL)
            out = proc.communicate(timeout=30)[0]
    assert f"{base}/#/experiments/{exp['experiment_id']}/runs?workflowType=machine_learning" in out


def run_stage_cmd(smoke, stage: str, runs: Path, extra_env: dict[str, str] | None = None,
                  profile: str = "tiny") -> subprocess.CompletedProcess:
    env = {**smoke["env"], "MMX_RUNS_DIR": str(runs), **(extra_env or {})}
    return subprocess.run([sys.executable, "-m", "mmx_bench", "train", stage, "--profile", profile], cwd=REPO_ROOT,
                          env=env, capture_output=True, text=True, timeout=300)


# windows: its WindowBest (each window's best epoch so far) must come back from last.ckpt too
@pytest.mark.parametrize("stage", ["s11", "windows"])
def test_kill_9_then_rerun_resumes_the_same_run_and_matches_an_uninterrupted_one(smoke, tmp_path, stage) -> None:
    from mmx_bench import tracking

    killed = run_stage_cmd(smoke, stage, tmp_path / "runs", {"MMX_FAULT": "kill@5"})  # epoch 2 of 2
    assert killed.returncode == -9
    work = tmp_path / "runs" / "tiny" / "seed0" / stage
    run_id = (work / "mlflow_run_id").read_text()
    assert (work / "checkpoints" / "last.ckpt").is_file() and not (work.parent / f"{stage}.pt").exists()
    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    assert c.get_run(run_id).info.status == "RUNNING"  # a killed run never reaches a table (FINISHED only)
    assert float((work / "elapsed_s").read_text()) > 0  # the time up to epoch 1's checkpoint
    (work / "elapsed_s").write_text("10000.0\n")  # as if that attempt had been long: the resumed run must add it

    resumed = run_stage_cmd(smoke, stage, tmp_path / "runs")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resuming MLflow run {run_id}" in resumed.stdout
    assert c.get_run(run_id).info.status == "FINISHED"
    assert c.get_run(run_id).data.metrics["wall_time_s"] >= 10000.0  # both attempts' time, not the last's
    ours = [r for r in tracking.find_runs(c, "mmx-tiny", f"tags.`mmx.network` = '{stage}'", ("FINISHED", "RUNNING"))
            if r.info.run_id == run_id]
    assert len(ours) == 1
    # The uninterrupted stage of the matrix (same seed, data and threads) gave the same numbers.
    matrix_run = torch_load_meta(smoke["root"] / "runs" / "tiny" / "seed0" / f"{stage}.pt")["run_id"]
    a, b = c.get_run(run_id).data.metrics, c.get_run(matrix_run).data.metrics
    same = [k for k in b if k.startswith("test_mse")]
    assert same and {k: a[k] for k in same} == {k: b[k] for k in same} and a["val_mse"] == b["val_mse"]


def torch_load_meta(path: Path) -> dict:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)["meta"]


def test_a_failing_stage_is_marked_failed_and_not_tabled(smoke, tmp_path) -> None:
    from mmx_bench import tracking

    failed = run_stage_cmd(smoke, "three_cameras", tmp_path / "runs", {"MMX_FAULT": "raise@1"})
    assert failed.returncode != 0 and "injected failure at step 1" in failed.stderr
    run_id = (tmp_path / "runs" / "tiny" / "seed0" / "three_cameras" / "mlflow_run_id").read_text()
    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    assert c.get_run(run_id).info.status == "FAILED"
    subprocess.run(["make", "table3", "PROFILE=tiny"], cwd=REPO_ROOT, env=smoke["env"], check=True,
                   capture_output=True, timeout=120)
    matrix_run = torch_load_meta(smoke["root"] / "runs" / "tiny" / "seed0" / "three_cameras.pt")["run_id"]
    row = next(r for r in read_csv(smoke["root"] / "results/tiny/table3.csv") if r["network"] == "three_cameras")
    assert float(row["mse_mean"]) == pytest.approx(c.get_run(matrix_run).data.metrics["test_mse_case0"], rel=1e-5)


def test_a_finished_stage_whose_file_was_deleted_is_restored_not_trained_again(smoke, tmp_path) -> None:
    # make's .DELETE_ON_ERROR removes the .pt when an interrupt comes after the run was recorded
    from mmx_bench import tracking

    runs = tmp_path / "runs"
    first = run_stage_cmd(smoke, "lidar_only", runs)
    assert first.returncode == 0, first.stderr[-2000:]
    pt = runs / "tiny" / "seed0" / "lidar_only.pt"
    run_id = torch_load_meta(pt)["run_id"]
    pt.unlink()
    c = tracking.client(smoke["env"]["MLFLOW_TRACKING_URI"])
    n_runs = len(tracking.find_runs(c, "mmx-tiny", "tags.`mmx.network` = 'lidar_only'", ("FINISHED", "RUNNING")))
    again = run_stage_cmd(smoke, "lidar_only", runs)
    assert again.returncode == 0 and "restored" in again.stdout and "epoch" not in again.stdout
    assert torch_load_meta(pt)["run_id"] == run_id
    assert len(tracking.find_runs(c, "mmx-tiny", "tags.`mmx.network` = 'lidar_only'", ("FINISHED", "RUNNING"))) \
        == n_runs
