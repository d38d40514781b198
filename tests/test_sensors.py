"""Failure cases, deterministic draws and the LiDAR crop (docs/design.md sections 2-3)."""

import pytest
import torch

from mmx_bench.sensors import (
    NO_CAMERA,
    apply_failure,
    crop_lidar,
    crop_start,
    eval_camera_choice,
    failure_masks,
    keyed_uniform_int,
    train_draws,
)


def raw(b: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.full((b, 3, 3, 120, 192), 7, dtype=torch.uint8), torch.full((b, 2, 16, 450), 0.5)


@pytest.mark.parametrize(("case", "off_cols"), [(0, []), (2, range(0, 450)), (3, range(0, 150)),
                                                (4, range(150, 300)), (5, range(300, 450))])
def test_lidar_cases_zero_exactly_their_columns(case: int, off_cols: range) -> None:
    cams, lidar = raw(2)
    c2, l2 = apply_failure(cams, lidar, torch.full((2,), case), torch.full((2,), 0))
    off = torch.zeros(450, dtype=torch.bool)
    off[list(off_cols)] = True
    assert (l2[..., off] == 0).all() and (l2[..., ~off] == 0.5).all()
    assert (c2 == 7).all()  # cameras stay on (the camera draw only matters in case 1)


def test_case1_disables_the_drawn_camera_and_keeps_lidar() -> None:
    cams, lidar = raw(4)
    choice = torch.tensor([NO_CAMERA, 0, 1, 2])
    c2, l2 = apply_failure(cams, lidar, torch.ones(4, dtype=torch.long), choice)
    on = (c2.flatten(2) == 7).all(2)
    assert on.tolist() == [[True, True, True], [False, True, True], [True, False, True], [True, True, False]]
    assert (c2.flatten(2)[~on] == 0).all()
    assert (l2 == 0.5).all()


def test_masks_refuse_bad_cases() -> None:
    with pytest.raises(ValueError, match="failure case values"):
        failure_masks(torch.tensor([6]), torch.tensor([0]))


def test_eval_choice_depends_only_on_dataset_split_and_index() -> None:
    idx = torch.arange(4000)
    a = eval_camera_choice("fp1", "test", idx)
    assert torch.equal(a, eval_camera_choice("fp1", "test", idx))
    assert torch.equal(a[1000:1010], eval_camera_choice("fp1", "test", idx[1000:1010]))  # batch-order free
    assert not torch.equal(a, eval_camera_choice("fp2", "test", idx))
    assert not torch.equal(a, eval_camera_choice("fp1", "val", idx))
    counts = torch.bincount(a + 1, minlength=4)
    assert set(a.unique().tolist()) == {-1, 0, 1, 2} and (counts > 900).all()  # uniform over 4 choices


def test_train_draws_follow_seed_and_epoch_and_the_allowed_cases() -> None:
    idx = torch.arange(2000)
    case, cam = train_draws(0, 0, idx, [1, 2, 3, 4, 5])
    assert set(case.unique().tolist()) == {1, 2, 3, 4, 5} and set(cam.unique().tolist()) == {-1, 0, 1, 2}
    assert torch.equal(case, train_draws(0, 0, idx, [1, 2, 3, 4, 5])[0])
    assert not torch.equal(case, train_draws(1, 0, idx, [1, 2, 3, 4, 5])[0])  # seed 0 vs 1 differ
    assert not torch.equal(case, train_draws(0, 1, idx, [1, 2, 3, 4, 5])[0])
    assert (train_draws(0, 0, idx, [2])[0] == 2).all()
    with pytest.raises(ValueError, match="failure case 9"):
        train_draws(0, 0, idx, [9])


def test_crop_maps_gate_values_to_the_five_windows() -> None:
    g = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0, -2.0, 0.333])
    assert crop_start(g).tolist() == [0, 75, 150, 225, 300, 0, 200]
    lidar = torch.arange(450.0).expand(7, 2, 16, 450).contiguous()
    crop = crop_lidar(lidar, g)
    assert crop.shape == (7, 2, 16, 150)
    assert crop[:, 0, 0, 0].tolist() == [0, 75, 150, 225, 300, 0, 200]
    assert torch.equal(crop_lidar(lidar[3:4], g[3:4]), crop[3:4])  # batch-1 fast path agrees


def test_a_gate_value_that_is_not_a_number_crops_inside_the_scan() -> None:
    from mmx_bench.sensors import WINDOW_STARTS, crop_start

    g = torch.tensor([float("nan"), float("inf"), -float("inf"), 3e38, 0.0])
    assert crop_start(g).tolist() == [WINDOW_STARTS[2], WINDOW_STARTS[4], WINDOW_STARTS[0], WINDOW_STARTS[4],
                                      WINDOW_STARTS[2]]


def test_keyed_draws_are_pure_in_range_and_about_uniform() -> None:
    import numpy as np

    idx = np.arange(50_000)
    a = keyed_uniform_int(("case", 3, "train"), idx, 5)
    assert a.dtype == np.int64 and a.min() == 0 and a.max() == 4
    np.testing.assert_array_equal(a, keyed_uniform_int(("case", 3, "train"), torch.arange(50_000), 5))
    np.testing.assert_array_equal(a[::-7], keyed_uniform_int(("case", 3, "train"), idx[::-7], 5))  # per index
    assert (a != keyed_uniform_int(("case", 4, "train"), idx, 5)).mean() > 0.7  # another key: other draws
    counts = np.bincount(a, minlength=5)
    assert np.abs(counts / len(a) - 0.2).max() < 0.01, counts
