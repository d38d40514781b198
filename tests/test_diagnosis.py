"""Diagnosis parts: fixed windows, their metrics, MMEN's forced routes, the crop on disabled columns,
the mixture fusion of the stage networks, and the verdict rule every claim uses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mmx_bench import evaluate
from mmx_bench.nets import create_network
from mmx_bench.nets.fusion import gated_fusion
from mmx_bench.report import verdicts
from mmx_bench.report.tables import stat
from mmx_bench.sensors import CAMS_SHAPE, LIDAR_INDEX, LIDAR_SHAPE
from mmx_bench.train import losses
from mmx_bench.train.diagnosis import ForcedRoutes, mmen_routes_metrics, overlap_share


def _batch(b: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, 256, (b, *CAMS_SHAPE), dtype=torch.uint8, generator=g),
            torch.rand(b, *LIDAR_SHAPE, generator=g))


def test_fixed_windows_train_each_pair_as_if_alone() -> None:
    """The summed loss gives each window's expert exactly the gradient of its own MSE."""
    torch.manual_seed(0)
    net = create_network("lidar_windows").train()
    cams, lidar = _batch()
    y = torch.tensor([0.5, -0.2, 0.0, 1.0])
    losses.windows_loss(net.forward_aux(cams, lidar)["window_steer"], y).backward()
    joint = [p.grad.clone() for p in net.experts[2].parameters()]
    net.zero_grad()
    ws = net.forward_aux(cams, lidar)["window_steer"]
    torch.nn.functional.mse_loss(ws[:, 2], y).backward()
    for a, p in zip(joint, net.experts[2].parameters(), strict=True):
        torch.testing.assert_close(a, p.grad)


def test_window_metrics_pick_the_best_window_and_the_turn_side_rule() -> None:
    y = np.array([0.9, -0.9, 0.0, 0.1])
    ws = np.zeros((4, 5))
    ws[:, 2] = y  # the centre window is perfect
    ws[0, 4], ws[1, 0] = 0.9, -0.9  # the turn-side windows are right in the turns
    m = evaluate.window_metrics({"window_steer": ws, "steer": y})
    assert m["test_mse_window_center"] == 0 and m["test_mse_window_best"] == 0
    assert m["test_mse_window_rule"] == 0  # turns: the side windows; else the centre
    assert m["test_mse_window_leftmost"] == pytest.approx(np.mean((ws[:, 0] - y) ** 2))
    assert "test_mse_window_center_bin3" in m


@pytest.mark.parametrize("how", ["sum", "concat"])
def test_gated_fusion_sums_or_concatenates_the_scaled_features(how: str) -> None:
    f = torch.arange(12.0).reshape(1, 3, 4)
    g = torch.tensor([[0.5, 0.25, 0.25]])
    out = gated_fusion(f, g, how)
    want = (f * g[:, :, None]).sum(1) if how == "sum" else (f * g[:, :, None]).flatten(1)
    torch.testing.assert_close(out, want)
    with pytest.raises(ValueError, match="expected 'sum' or 'concat'"):
        gated_fusion(f, g, "max")


def test_stage_networks_fuse_as_a_mixture_and_the_ablations_concatenate() -> None:
    assert create_network("s11").head.net[0].in_features == 512
    assert create_network("s21").head.net[0].in_features == 512
    assert create_network("s11_concat").head.net[0].in_features == 5 * 512
    assert create_network("s21_concat").head.net[0].in_features == 4 * 512
    assert create_network("netgated").head.net[0].in_features == 4 * 512  # its Table III row


def test_forced_routes_match_mmen_forced_by_hand() -> None:
    torch.manual_seed(0)
    mmen = create_network("mmen").eval()
    cams, lidar = _batch()
    with torch.no_grad():
        out = ForcedRoutes(mmen).forward_aux(cams, lidar)
        for r in range(4):
            want = mmen.forward_aux(cams, lidar, route=torch.full((4,), r))["steer"]
            torch.testing.assert_close(out[f"steer_route{r}"], want)
        torch.testing.assert_close(out["steer"], mmen(cams, lidar))


def test_overlap_share_of_the_crop_with_the_disabled_columns() -> None:
    g_l = np.array([-1.0, 0.0, 1.0, -0.5])  # crops start at 0, 150, 300, 75
    np.testing.assert_allclose(overlap_share(g_l, 3), [1.0, 0.0, 0.0, 0.5])
    np.testing.assert_allclose(overlap_share(g_l, 5), [0.0, 0.0, 1.0, 0.0])


def test_route_metrics_regret_against_the_best_fixed_route() -> None:
    y = np.array([0.0, 0.5, 1.0])
    p = {"steer": y, "pred": y + 0.1, "route": np.array([LIDAR_INDEX, LIDAR_INDEX, 0]),
         "g_l_forced": np.array([-1.0, 0.0, 0.0]),
         "steer_route0": y + 0.2, "steer_route1": y + 0.3, "steer_route2": y + 0.3, "steer_route3": y + 0.05}
    m = mmen_routes_metrics({3: p})
    assert m["test_mse_case3_best_route"] == pytest.approx(0.0025)
    assert m["test_regret_case3"] == pytest.approx(0.01 - 0.0025)
    assert m["test_lidar_routed_case3"] == pytest.approx(2 / 3)
    assert m["test_crop_hits_disabled_case3"] == pytest.approx(1 / 3)  # frame 0: LiDAR, crop on columns 0-149


def test_verdicts_follow_the_paired_interval() -> None:
    a = {0: 0.20, 1: 0.21, 2: 0.22}
    b = {0: 0.10, 1: 0.11, 2: 0.12}
    p = verdicts.paired(a, b)
    assert verdicts.directional(p, +1) == verdicts.HOLDS and verdicts.directional(p, -1) == verdicts.CONTRADICTED
    assert verdicts.equivalent(p, 0.2) == verdicts.HOLDS and verdicts.equivalent(p, 0.05) == verdicts.CONTRADICTED
    noisy = verdicts.paired({0: 0.2, 1: 0.1, 2: 0.3}, {0: 0.1, 1: 0.25, 2: 0.2})
    assert verdicts.directional(noisy, +1) == verdicts.NOT_RESOLVED
    one = verdicts.paired({0: 0.3}, {0: 0.1})
    assert verdicts.directional(one, +1) == verdicts.NOT_RESOLVED == verdicts.equivalent(one, 1.0)
    assert verdicts.at_least(stat([1.0, 1.0, 0.99]), 0.95) == verdicts.HOLDS
    assert verdicts.at_least(stat([0.5, 0.6, 0.55]), 0.95) == verdicts.CONTRADICTED
    # "above" is strict: a rank correlation of exactly 0 on every seed does not say the order predicts
    assert verdicts.at_least(stat([0.0, 0.0, 0.0]), 0.0) == verdicts.HOLDS
    assert verdicts.above(stat([0.0, 0.0, 0.0]), 0.0) == verdicts.CONTRADICTED
    assert verdicts.above(stat([0.5, 0.6, 0.55]), 0.0) == verdicts.HOLDS
    assert verdicts.above(stat([-0.5, 0.6, 0.55]), 0.0) == verdicts.NOT_RESOLVED
    h, c, n = verdicts.HOLDS, verdicts.CONTRADICTED, verdicts.NOT_RESOLVED
    assert [verdicts.all_of(v) for v in ([h, h], [h, n], [h, c, n], [])] == [h, n, c, n]


def test_window_best_keeps_each_window_from_its_own_best_epoch_and_resumes() -> None:
    """Window j comes back as it was at the epoch of its own lowest val MSE, not the summed loss's epoch."""
    from types import SimpleNamespace

    from mmx_bench.sensors import WINDOW_NAMES
    from mmx_bench.train.selection import WindowBest, window_metric

    net = create_network("lidar_windows")
    cb = WindowBest()
    epochs = [[0.5, 0.9, 0.9, 0.9, 0.9], [0.9, 0.1, 0.1, 0.1, 0.1]]  # summed: epoch 2 wins; window 0: epoch 1
    snapshots = []
    for e, scores in enumerate(epochs):
        with torch.no_grad():
            for p in net.parameters():
                p.fill_(float(e))
        snapshots.append({k: v.clone() for k, v in net.state_dict().items()})
        metrics = {window_metric(n): torch.tensor(s) for n, s in zip(WINDOW_NAMES, scores, strict=True)}
        cb.on_validation_end(SimpleNamespace(sanity_checking=False, callback_metrics=metrics), SimpleNamespace(net=net))
    resumed = WindowBest()
    resumed.load_state_dict(cb.state_dict())  # as Lightning restores it from last.ckpt
    for keeper in (cb, resumed):
        with torch.no_grad():
            for p in net.parameters():
                p.fill_(7.0)
        assert keeper.apply(net) == pytest.approx(0.5 + 4 * 0.1)
        state = net.state_dict()
        for k, v in state.items():
            want = snapshots[0 if k.split(".")[1] == "0" else 1][k]
            torch.testing.assert_close(v, want, msg=k)
    with pytest.raises(RuntimeError, match="no validated epoch"):
        WindowBest().apply(net)


def test_the_best_window_is_the_one_with_the_lowest_validation_mse_not_test() -> None:
    from mmx_bench.sensors import WINDOW_NAMES
    from mmx_bench.train.selection import chosen_window_metrics, window_metric

    val = [0.3, 0.2, 0.1, 0.4, 0.5]  # the centre window validates best
    test = {f"test_mse_window_{n}": t for n, t in zip(WINDOW_NAMES, [0.05, 0.9, 0.7, 0.8, 0.6], strict=True)}
    m = chosen_window_metrics(val, test)
    assert m["test_mse_window_chosen"] == 0.7  # the centre's test MSE, not the lowest test MSE (0.05)
    assert [m[window_metric(n)] for n in WINDOW_NAMES] == val
