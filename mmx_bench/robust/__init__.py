"""Robustness beyond zeroed sensors (docs/design.md section 8c).

``corruptions``: seeded per-sample corruptions of the raw test batch at severities 1-5, the same
bytes for every network; ``run``: one trained network of one seed evaluated under every corruption
and severity, logged to MLflow (``mmx.kind = robustness``).
"""
