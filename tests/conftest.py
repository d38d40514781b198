"""Shared fixtures and the split of ``make test`` over two pytest-xdist workers.

The data fixtures live in conftest_data.py (a tiny simulated dataset).
"""

import os

import pytest
from conftest_data import TINY, tiny_dataset  # noqa: F401


def pytest_configure(config: pytest.Config) -> None:
    # Under xdist (make test) each worker's torch uses one thread: the end-to-end file's make -j2 already
    # runs a process per core, and OpenMP threads that outnumber the cores spin instead of working.
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # --dist loadgroup: the end-to-end file (its module fixture builds the tiny matrix once) on one worker,
    # every other test on the other, so no module or session fixture is built twice.
    for item in items:
        item.add_marker(pytest.mark.xdist_group("e2e" if item.path.name == "test_pipeline.py" else "unit"))
