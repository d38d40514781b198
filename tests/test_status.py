"""make status: the plan read from make's dry run, each stage's state, the time left from the finished stages."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mmx_bench.config import REPO_ROOT
from mmx_bench.train import matrix, status
from mmx_bench.train.checkpoints import stage_paths
from mmx_bench.train.stages import hold_stage_lock

DRY_RUN = """\
.venv/bin/python -m mmx_bench train s11 --profile cpu --seed 0 --matrix-seeds "0 1"
.venv/bin/python -m mmx_bench train s11 --profile cpu --seed 1 --matrix-seeds "0 1"
make[1]: Entering directory '/repo'
.venv/bin/python -m mmx_bench train s11 --profile cpu --seed 0 --matrix-seeds "0 1"
.venv/bin/python -m mmx_bench train s11_noreg --profile cpu --seed 0 --matrix-seeds "0 1"
.venv/bin/python -m mmx_bench drive-net mmen --profile cpu --seed 0
.venv/bin/python -m mmx_bench drive-net mmen --profile cpu --seed 0
.venv/bin/python -m mmx_bench robustness-net baseline --profile cpu --seed 1
.venv/bin/python -m mmx_bench table2 --profile cpu --seeds "0 1"
.venv/bin/python -m mmx_bench report --profile cpu --seeds "0 1"
.venv/bin/python -m mmx_bench table2 --profile cpu --seeds "0 1"
"""


def test_the_plan_lists_each_command_once_in_makes_order() -> None:
    plan = status.read_plan(DRY_RUN.splitlines())
    assert plan.stages == [("s11", 0), ("s11", 1), ("s11_noreg", 0)]  # a dry run repeats what later steps need
    assert plan.evaluations == {"drive-net": {("mmen", 0)}, "robustness-net": {("baseline", 1)}}
    assert plan.commands == ["table2", "report"]


def _finish(tag: str, seed: int, stage: str, wall_time_s: float) -> None:
    f = stage_paths(tag, seed).final(stage)
    f.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {}, "meta": {"metrics": {"wall_time_s": wall_time_s}}}, f)


def test_stage_states_and_the_time_left(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MMX_RUNS_DIR", str(tmp_path))
    _finish("cpu", 0, "lidar_only", 100.0 * matrix.stage_cost("lidar_only"))  # 100 s per cost unit
    _finish("cpu", 1, "lidar_only", 100.0 * matrix.stage_cost("lidar_only"))
    assert status.stage_state("cpu", 0, "lidar_only") == "finished"
    assert status.stage_state("cpu", 0, "s11") == "not started"
    work = stage_paths("cpu", 0).workdir("s11")
    work.mkdir(parents=True)
    assert status.stage_state("cpu", 0, "s11") == "stopped"  # a work folder, no trainer: make resumes it
    # a trainer's lock holds its PID; the status reads it and never takes the lock (a trainer starting just
    # then would refuse), so the stand-in trainer is a live process with mmx_bench on its command line
    trainer = subprocess.Popen([sys.executable, "-c", "import time; print(flush=True); time.sleep(60)", "mmx_bench"],
                               stdout=subprocess.PIPE)
    try:
        # Popen can return while the kernel is still inside exec, when /proc/PID/cmdline reads empty (CI saw it):
        # wait for the stand-in to be up, as a real trainer is long before it writes its lock
        trainer.stdout.readline()
        (work / ".lock").write_text(str(trainer.pid))
        assert status.stage_state("cpu", 0, "s11") == f"running (PID {trainer.pid})"
    finally:
        trainer.kill()
        trainer.wait()
        trainer.stdout.close()
    assert status.stage_state("cpu", 0, "s11") == "stopped"  # its trainer is gone
    (work / ".lock").write_text(str(os.getpid()))  # a live PID that is not a trainer (pytest)
    assert status.stage_state("cpu", 0, "s11") == "stopped"
    lock = hold_stage_lock(work, "s11", 0)  # the lock as a trainer takes it: the status leaves it alone
    lock.close()

    done = stage_paths("cpu", 1).evaluation("drive", "baseline")  # a finished drive of one network and seed
    done.parent.mkdir(parents=True)
    done.write_text("{}")
    plan = status.read_plan(DRY_RUN.splitlines())
    text = status.status(plan, "cpu", [0, 1], jobs=2)
    with pytest.raises(ValueError, match="jobs 0: expected 1 or more"):
        status.status(plan, "cpu", [0, 1], jobs=0)
    left = 100.0 * (2 * matrix.stage_cost("s11") + matrix.stage_cost("s11_noreg"))
    from mmx_bench.io import fmt_s

    assert text.startswith(f"[status] cpu, seeds 0 1: 2 stages finished, 3 left, about {fmt_s(left)} of stage time "
                           f"(about {fmt_s(left / 2)} with make -j2)")
    assert f"| matrix | 2 | 2 | {fmt_s(200.0 * matrix.stage_cost('s11'))} |" in text
    assert f"| ablations | 0 | 1 | {fmt_s(100.0 * matrix.stage_cost('s11_noreg'))} |" in text
    assert "In flight: s11 seed 0: stopped" in text
    assert "Then: drive-net 1 left (1 done); robustness-net 1 left (0 done); table2, report" in text


def test_make_status_reads_makes_own_plan(tmp_path: Path) -> None:
    env = {**os.environ, "MMX_RUNS_DIR": str(tmp_path / "runs"), "MMX_DATA_DIR": str(tmp_path / "data"),
           "MMX_RESULTS_DIR": str(tmp_path / "results")}
    out = subprocess.run(["make", "--no-print-directory", "status", "PROFILE=tiny", "SEEDS=0 1"], cwd=REPO_ROOT,
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    n_matrix = 2 * len(matrix.list_stages("matrix"))
    assert out.stdout.startswith("[status] tiny, seeds 0 1: 0 stages finished, ")
    assert f"| matrix | 0 | {n_matrix} | ? |" in out.stdout  # nothing finished: no time to spread yet
    from mmx_bench.drive.run import drive_networks

    assert f"drive-net {2 * len(drive_networks())} left (0 done)" in out.stdout
    assert out.stdout.splitlines()[-1].endswith(", register, report")


def test_a_file_make_will_redo_counts_as_left_and_check_seeds_count_too(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MMX_RUNS_DIR", str(tmp_path))
    _finish("cpu", 0, "s11", 100.0)
    _finish("cpu", 2, "lidar_only", 100.0)  # a check seed beyond SEEDS
    plan = status.read_plan(DRY_RUN.splitlines())  # plans s11 of seed 0 again (a newer prerequisite)
    text = status.status(plan, "cpu", [0, 1])
    assert text.startswith("[status] cpu, seeds 0 1: 0 stages finished, 3 left, their time is estimated")
    assert "| matrix | 0 | 2 | ? |" in text
    text = status.status(status.read_plan(DRY_RUN.replace("--seed 1 ", "--seed 2 ").splitlines()), "cpu", [0])
    assert text.startswith("[status] cpu, seeds 0 2: 1 stages finished, 3 left, about ")
