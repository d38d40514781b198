"""Fixtures for the data tests: a tiny simulated dataset, made once per session.

Import from tests/conftest.py (``from tests.conftest_data import *``) or directly.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from mmx_bench.config import DataConfig

TINY = DataConfig(train=70, val=21, test=21, seed=3, maps_train=2, maps_val=1, maps_test=1)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid dataset folder (112 frames, 4 maps), written with one worker."""
    from mmx_bench.sim.generate import simulate_dataset

    return simulate_dataset(tmp_path_factory.mktemp("data") / "tiny", TINY, workers=1, progress=False)
