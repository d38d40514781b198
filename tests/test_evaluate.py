"""Gate statistics of the evaluation (Fig. 8's confidence and usage) and the ablation claims' verdicts."""

import math

import numpy as np
import pandas as pd
import pytest

from mmx_bench import evaluate
from mmx_bench.report import ablations, verdicts
from mmx_bench.report.tables import RunIndex


def test_gate_stats_of_one_hot_and_uniform_gates() -> None:
    one_hot = np.eye(5)[[0, 0, 2, 4]]
    s = evaluate.gate_stats(one_hot)
    assert s["gate_max"] == pytest.approx(1) and s["gate_entropy"] == pytest.approx(0, abs=1e-9)
    assert (s["usage_leftmost"], s["usage_left"], s["usage_center"], s["usage_rightmost"]) == (0.5, 0, 0.25, 0.25)
    u = evaluate.gate_stats(np.full((3, 4), 0.25))
    assert u["gate_max"] == pytest.approx(0.25) and u["gate_entropy"] == pytest.approx(math.log(4))
    assert set(u) == {"gate_max", "gate_entropy", "usage_left", "usage_center", "usage_right", "usage_lidar"}


def test_gate_probabilities_prefer_the_soft_gate_and_else_softmax_the_logits() -> None:
    g = np.array([[0.7, 0.3]])
    np.testing.assert_allclose(evaluate.gate_probabilities({"gate": g, "gate_logits": np.zeros((1, 2))}), g)
    np.testing.assert_allclose(evaluate.gate_probabilities({"gate": g}), g)
    p = evaluate.gate_probabilities({"gate_logits": np.array([[0.0, math.log(3)]])})
    np.testing.assert_allclose(p, [[0.25, 0.75]])
    assert evaluate.gate_probabilities({"pred": np.zeros(1)}) is None


def test_gate_values_of_a_predictions_table_read_the_flattened_columns_in_order() -> None:
    df = pd.DataFrame({"gate_logits_10": [0.0], "gate_logits_2": [0.0], **{f"gate_logits_{j}": [0.0] for j in
                                                                         (0, 1, 3, 4, 5, 6, 7, 8, 9)}})
    assert ablations.columns_2d(df, "gate_logits").shape == (1, 11)
    df = pd.DataFrame({"gate_0": [0.9], "gate_1": [0.1], "gate_logits_0": [5.0], "gate_logits_1": [0.0]})
    np.testing.assert_allclose(ablations.gate_values(df), [[0.9, 0.1]])


class _Run:
    def __init__(self, metrics: dict[str, float]) -> None:
        from types import SimpleNamespace

        self.data = SimpleNamespace(metrics=metrics, tags={}, params={})


def _claims(e2e: list[float], steps: list[float], conf: list[tuple[float, float]]) -> str:
    idx = RunIndex({**{("mmen_e2e", s): _Run({"test_mse_avg": v}) for s, v in enumerate(e2e)},
                    **{("mmen", s): _Run({"test_mse_avg": v}) for s, v in enumerate(steps)}})
    s11 = {"s11": ablations.Cell({"gate_max": {s: a for s, (a, _) in enumerate(conf)}}),
           "s11_nosparsity": ablations.Cell({"gate_max": {s: b for s, (_, b) in enumerate(conf)}}),
           "s11_noentropy": ablations.Cell({})}
    return verdicts.claims_markdown(ablations.ablation_claims(idx, s11, {}))


def test_claims_hold_only_when_the_paired_interval_excludes_zero_on_the_claimed_side() -> None:
    text = _claims([0.20, 0.21, 0.22], [0.10, 0.11, 0.12], [(0.6, 0.4), (0.7, 0.5), (0.65, 0.45)]).splitlines()
    assert "**holds**" in text[0] and "**holds**" in text[1]
    text = _claims([0.10, 0.11, 0.12], [0.20, 0.21, 0.22], [(0.5, 0.6), (0.4, 0.5), (0.3, 0.2)]).splitlines()
    assert "**contradicted**" in text[0] and "**not resolved**" in text[1]
    # no step-2.1 cells, no windows-used numbers: nothing to judge, and the line says the runs are missing
    assert all("n/a (missing runs)" in line and "**not resolved**" in line for line in text[2:4])


def test_one_seed_reports_only_the_direction() -> None:
    text = _claims([0.3], [0.2], [(0.4, 0.5)]).splitlines()
    assert "over 1 seed(s)" in text[0] and "the direction agrees with the claim" in text[0]
    assert "does not agree" in text[1] and "holds" not in text[1]


def test_one_seed_of_a_diverged_run_never_agrees_with_a_claim() -> None:
    # a NaN difference (a run that diverged) has no direction: it agrees with neither sign of a claim
    for sign in (+1, -1):
        c = verdicts.pair_claim("x", "x", "-", {0: float("nan")}, {0: 0.5}, sign, "w")
        assert "does not agree" in c.detail and c.verdict == "not resolved"
    assert "the direction agrees" in verdicts.pair_claim("x", "x", "-", {0: 0.4}, {0: 0.5}, -1, "w").detail
