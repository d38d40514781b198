"""Table statistics and the stage files' generated make rules."""

import math

import pytest

from mmx_bench.report.tables import stat
from mmx_bench.train import matrix


def test_stat_mean_std_and_t_interval() -> None:
    s = stat([0.02, 0.03, 0.04])
    assert s.mean == pytest.approx(0.03) and s.std == pytest.approx(0.01) and s.n == 3
    assert s.hi - s.mean == pytest.approx(4.303 * 0.01 / math.sqrt(3))
    one = stat([0.5])
    assert one.n == 1 and math.isnan(one.std) and one.cell() == "0.500"
    assert stat([]).cell() == "missing"


def test_matrix_rules_are_in_sync_with_the_stage_files() -> None:
    assert matrix.MATRIX_MK.read_text() == matrix.rules(), "run `make matrix-rules` and commit experiments/matrix.mk"


def test_s3_needs_s13_s21_case2_and_s22() -> None:
    rules = matrix.rules()
    assert "$(RUNS)/seed%/s3.pt: $(RUNS)/seed%/s13.pt $(RUNS)/seed%/s21_case2.pt $(RUNS)/seed%/s22.pt" in rules
