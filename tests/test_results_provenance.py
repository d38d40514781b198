"""The committed results come from one commit and one dataset (README, Results): every table of a profile's
results folder names the same single commit and the same dataset in its provenance line."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mmx_bench.config import REPO_ROOT

LINE = re.compile(r"^Profile `(?P<tag>[^`]+)`, dataset `(?P<dataset>[0-9a-f]{64})`, from MLflow runs of commit\(s\) "
                  r"(?P<commits>[^;]+);", re.M)
NOT_TABLES = ("archive", "calibration")  # earlier data's results and the calibration's probes
FOLDERS = sorted(p for p in (REPO_ROOT / "results").iterdir() if p.is_dir() and p.name not in NOT_TABLES)


@pytest.mark.parametrize("folder", FOLDERS, ids=[p.name for p in FOLDERS])
def test_a_results_folder_comes_from_one_commit_and_one_dataset(folder: Path) -> None:
    seen = {}
    for md in sorted(folder.glob("*.md")):
        m = LINE.search(md.read_text())
        assert m, f"{md}: no provenance line"
        seen[md.name] = (m["tag"], m["dataset"], m["commits"].strip())
    assert seen, f"{folder}: no tables"
    assert len({v for v in seen.values()}) == 1 and "," not in next(iter(seen.values()))[2], seen
