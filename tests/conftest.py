"""Shared fixtures. The data fixtures live in conftest_data.py (a tiny simulated dataset)."""

from conftest_data import TINY, tiny_dataset  # noqa: F401
