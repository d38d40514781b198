"""``mmx-bench train`` as a user calls it, on its own small store and dataset (not the end-to-end matrix, so
these run beside it under ``make test``): bad requests refused in one line before any work, a second
trainer of a stage refused, and the multi-process (DDP) path."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mmx_bench.config import REPO_ROOT

pytestmark = pytest.mark.slow


@pytest.fixture
def stage_env(tmp_path: Path, tiny_dataset: Path) -> dict[str, str]:
    """A fresh MLflow store and runs folder; the tiny profile's default dataset is the session's tiny one."""
    return {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/mlflow.db",
            "MMX_RUNS_DIR": str(tmp_path / "runs"), "MMX_DATA_DIR": str(tiny_dataset.parent),
            "MMX_RESULTS_DIR": str(tmp_path / "results"), "MMX_THREADS": "1"}


def test_ddp_on_two_cpu_processes_trains_one_run(stage_env, tiny_dataset) -> None:
    """The paper profile's multi-GPU path, checked on CPU: DDP with 2 gloo processes, one MLflow run."""
    from mmx_bench import tracking

    proc = subprocess.run([sys.executable, "-m", "mmx_bench", "train", "lidar_only", "--profile", "tiny-ddp",
                           "--data", str(tiny_dataset)], cwd=REPO_ROOT, env=stage_env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "MEMBER: 2/2" in proc.stdout + proc.stderr
    c = tracking.client(stage_env["MLFLOW_TRACKING_URI"])
    runs = tracking.find_runs(c, "mmx-tiny-ddp", "", ("FINISHED", "RUNNING", "FAILED", "KILLED"))
    assert [(r.info.status, r.data.params["train.strategy"]) for r in runs] == [("FINISHED", "ddp")]
    assert (Path(stage_env["MMX_RUNS_DIR"]) / "tiny-ddp-tiny" / "seed0" / "lidar_only.pt").is_file()


@pytest.mark.parametrize(("env", "args", "msg"), [
    ({"MLFLOW_TRACKING_URI": "http://127.0.0.1:9"}, ["s11"], "MLFLOW_TRACKING_URI=http://127.0.0.1:9: unreachable"),
    ({}, ["s11", "--profile", "nope"], "unknown PROFILE 'nope'"),
    ({}, ["s99"], "unknown stage 's99'"),
    ({}, ["s11", "--data", "/nonexistent/ds"], "/nonexistent/ds"),
])
def test_bad_input_is_refused_in_one_line_before_any_work(stage_env, tmp_path, env, args, msg) -> None:
    runs = tmp_path / "runs"
    proc = subprocess.run([sys.executable, "-m", "mmx_bench", "train", *args, *(["--profile", "tiny"]
                          if "--profile" not in args else [])], cwd=REPO_ROOT, timeout=120, capture_output=True,
                          text=True, env={**stage_env, "MMX_RUNS_DIR": str(runs), **env})
    assert proc.returncode == 2 and msg in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not runs.exists()  # nothing written


@pytest.mark.parametrize("fault", ["nan", "flipped_byte"])
def test_training_verifies_the_data_first_and_refuses_in_one_line(stage_env, tiny_dataset, tmp_path,
                                                                  fault: str) -> None:
    import shutil

    import numpy as np

    ds = tmp_path / "bad_ds"
    shutil.copytree(tiny_dataset, ds)
    if fault == "nan":
        lidar = np.load(ds / "train" / "lidar.npy", mmap_mode="r+")
        lidar[:, 0, 8, 200] = np.nan
        lidar.flush()
        del lidar
        want = ["lidar.npy", "NaN or inf"]
    else:
        cams = np.load(ds / "train" / "cams.npy", mmap_mode="r+")
        cams[3, 1, 0, 5, 7] ^= 0x10  # one bit of one pixel
        cams.flush()
        del cams
        want = ["cams.npy", "content hash differs from the manifest"]
    proc = subprocess.run([sys.executable, "-m", "mmx_bench", "train", "lidar_only", "--profile", "tiny", "--data",
                           str(ds)], cwd=REPO_ROOT, env={**stage_env, "MMX_RUNS_DIR": str(tmp_path / "runs")},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and all(w in proc.stderr for w in want), proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()  # no run, no cache mark: nothing trained on those bytes
    val = subprocess.run([sys.executable, "-m", "mmx_bench", "data", "validate", str(ds)], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=120)
    assert val.returncode != 0 and want[0] in val.stdout + val.stderr


def test_a_second_trainer_of_the_same_stage_refuses_in_one_line(stage_env, tmp_path) -> None:
    import fcntl

    work = tmp_path / "runs" / "tiny" / "seed0" / "single_camera"
    work.mkdir(parents=True)
    with open(work / ".lock", "w") as f:  # a first trainer holds the stage
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write("12345")
        f.flush()
        second = subprocess.run([sys.executable, "-m", "mmx_bench", "train", "single_camera", "--profile", "tiny"],
                                cwd=REPO_ROOT, env={**stage_env, "MMX_RUNS_DIR": str(tmp_path / "runs")},
                                capture_output=True, text=True, timeout=300)
    assert second.returncode == 2 and "another trainer (PID 12345) is running it" in second.stderr
    assert len(second.stderr.strip().splitlines()) == 1 and not (work / "mlflow_run_id").exists()
