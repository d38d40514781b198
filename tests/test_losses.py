"""The paper's loss terms, checked against hand-computed values."""

import math

import pytest
import torch
import torch.nn.functional as F

from mmx_bench.train import losses


def test_sparsity_is_zero_for_one_hot_and_log_n_for_uniform() -> None:
    assert float(losses.sparsity_loss(torch.eye(4))) == pytest.approx(0.0, abs=1e-9)
    assert float(losses.sparsity_loss(torch.full((3, 4), 0.25))) == pytest.approx(math.log(4))


def test_nentropy_penalises_a_collapsed_batch() -> None:
    collapsed = torch.tensor([[1.0, 0, 0], [1.0, 0, 0]])
    spread = torch.eye(3)
    assert float(losses.nentropy_loss(collapsed)) == pytest.approx(0.0, abs=1e-9)
    assert float(losses.nentropy_loss(spread)) == pytest.approx(-math.log(3))  # minimised by spreading


def test_gated_loss_combines_the_three_terms() -> None:
    pred, y = torch.tensor([0.5, -0.5]), torch.tensor([0.0, 0.0])
    g = torch.tensor([[0.5, 0.5], [0.9, 0.1]])
    want = 0.25 + 0.1 * float(losses.sparsity_loss(g)) + 0.2 * float(losses.nentropy_loss(g))
    assert float(losses.gated_loss(pred, y, g, 0.1, 0.2)) == pytest.approx(want)


def test_kd_loss_is_t_squared_batchmean_kl() -> None:
    s, t = torch.tensor([[1.0, 2.0, 0.5]]), torch.tensor([[0.2, 0.1, 3.0]])
    p_t, p_s = F.softmax(t / 4, -1), F.softmax(s / 4, -1)
    want = 16 * float((p_t * (p_t.log() - p_s.log())).sum())
    assert float(losses.kd_loss(s, t, 4.0)) == pytest.approx(want, rel=1e-5)
    assert float(losses.kd_loss(t, t, 2.0)) == pytest.approx(0.0, abs=1e-6)


def test_distill_weights_point_nine_and_point_one() -> None:
    s, t = torch.randn(5, 4), torch.randn(5, 4)
    student = torch.tensor(2.0)
    want = 0.9 * float(losses.kd_loss(s, t, 2.0)) + 0.1 * 2.0
    assert float(losses.distill_loss(s, t, student, 2.0, 0.9)) == pytest.approx(want, rel=1e-6)


def test_sensor_dropout_aux_term_does_not_train_the_full_prediction() -> None:
    full = torch.tensor([0.3], requires_grad=True)
    sub = torch.tensor([0.1], requires_grad=True)
    losses.sensor_dropout_loss(sub, full, torch.tensor([0.0]), 1.0).backward()
    assert full.grad is None and float(sub.grad) == pytest.approx(2 * 0.1 + 2 * (0.1 - 0.3))
