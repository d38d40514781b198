"""mmx-bench: the Multi-modal Experts Network comparison, reproducible."""

__version__ = "0.1.0"
