"""The Makefile's plan: `make results` runs each step after the one it needs (dry runs, nothing trained)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from mmx_bench.config import REPO_ROOT
from mmx_bench.report.commands import REPORTS


def _make(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MMX_RUNS_DIR": str(tmp_path / "runs"), "MMX_DATA_DIR": str(tmp_path / "data"),
           "MMX_RESULTS_DIR": str(tmp_path / "results")}
    return subprocess.run(["make", "--no-print-directory", *args, "PROFILE=tiny", "SEEDS=0 1"], cwd=REPO_ROOT,
                          env=env, capture_output=True, text=True, timeout=120)


def test_make_results_runs_its_steps_in_order_and_every_report(tmp_path: Path) -> None:
    # MAKE=echo shows the steps the recipe runs, one sub-make each, without running them; register (it reopens
    # the training runs) and the report page come alone, so that make -j2 never runs a report beside them; the
    # claims judge the ablations too, so they come after them (before, they trained the ablations a step early);
    # walltime lists every finished stage, so it waits for table-precision's baseline_fp32
    steps = [line.split()[1:] for line in _make(tmp_path, "-n", "results", "MAKE=echo make").stdout.splitlines()
             if line.startswith("make ")]
    assert steps == [["flops", "fitness"], ["matrix"],
                     ["table1", "table2", "table3", "figures", "diagnose", "drive", "robustness"],
                     ["ablations"], ["table-ablations", "table-precision", "claims"], ["walltime"], ["register"],
                     ["report"]]
    assert {t for s in steps for t in s} >= set(REPORTS)  # every report of the suite is made
    dry = _make(tmp_path, "-n", "results")  # and each step's targets exist and plan their stages
    assert dry.returncode == 0 and "mmx_bench train s3 " in dry.stdout and "mmx_bench report " in dry.stdout


def test_the_tables_that_show_mmen_top2_train_it_first(tmp_path: Path) -> None:
    # table2.csv and table3 have mmen_top2 rows: a rule that did not name s3_top2 left them empty (table2) or
    # failed (table3) on a matrix whose s3_top2 had not been trained yet
    for target in ("table2", "table3"):
        dry = _make(tmp_path, "-n", target)
        assert dry.returncode == 0 and "mmx_bench train s3_top2 " in dry.stdout, target


def test_claims_drive_first(tmp_path: Path) -> None:
    # two of the claims are judged from the drive runs: a rule without them could table the claims before
    # the last network had driven (make -j2), or leave those two rows 'not resolved' on a fresh matrix
    dry = _make(tmp_path, "-n", "claims")
    assert dry.returncode == 0 and "mmx_bench drive-net mmen " in dry.stdout
    # an imported recording cannot be driven (drive-net refuses it): its claims table without the drive runs
    for generator, drives in (("mmx_bench.data.importers.rosbag", False), ("mmx_bench.sim", True)):
        data = tmp_path / generator
        data.mkdir()
        (data / "manifest.json").write_text(f'{{"source": {{"generator": "{generator}"}}}}')
        dry = _make(tmp_path, "-n", "claims", f"DATA={data}")
        assert dry.returncode == 0 and ("mmx_bench drive-net mmen " in dry.stdout) == drives, generator
        steps = _make(tmp_path, "-n", "results", "MAKE=echo make", f"DATA={data}").stdout
        assert ("drive" in steps.split()) == drives, steps  # nor does make results try to
