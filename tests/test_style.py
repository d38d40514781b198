"""The house rules that a linter does not check: short functions, modules of one job, no silenced types,
docs that stand alone."""

from __future__ import annotations

import ast
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted((ROOT / "mmx_bench").rglob("*.py"))
MAX_FUNCTION_LINES = 60
MAX_MODULE_LINES = 300


def _functions(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text())
    return [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
            if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_functions_fit_a_screen_and_modules_hold_one_job(path: Path) -> None:
    long = [(name, n) for name, n in _functions(path) if n > MAX_FUNCTION_LINES]
    assert not long, f"{path.relative_to(ROOT)}: functions over {MAX_FUNCTION_LINES} lines: {long}"
    n_lines = len(path.read_text().splitlines())
    assert n_lines <= MAX_MODULE_LINES, f"{path.relative_to(ROOT)}: {n_lines} lines (at most {MAX_MODULE_LINES})"


def test_no_silenced_type_errors() -> None:
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in [*MODULES, *sorted((ROOT / "tests").glob("*.py"))]
            for i, line in enumerate(p.read_text().splitlines(), 1) if "type: " + "ignore" in line]
    assert not hits, hits


def test_the_docs_stand_alone() -> None:
    """Nobody who clones the repository has the workplace's shared folder: nothing may point there."""
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    files = [ROOT / f for f in tracked if (ROOT / f).is_file()]
    hits = [str(p.relative_to(ROOT)) for p in files if "../" + "shared" in p.read_text(errors="replace")]
    assert not hits, hits
