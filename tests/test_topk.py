"""MMEN's top-2 extension (beyond the paper): the soft mixture restricted to the gate's two largest choices."""

import pytest
import torch

from mmx_bench.nets import create_network
from mmx_bench.sensors import LIDAR_INDEX
from tests.test_networks import MMEN_PARTS, batch, count_calls


def biased(net: torch.nn.Module, bias: list[float]) -> torch.nn.Module:
    with torch.no_grad():
        net.main_gate.fc.bias.copy_(torch.tensor(bias))
    return net


def test_top2_is_the_soft_mixture_when_the_other_two_gate_values_vanish() -> None:
    torch.manual_seed(0)
    net = biased(create_network("mmen_top2").eval(), [0.3, -1e4, -1e4, 1.0])
    with torch.no_grad():
        out = net.forward_aux(*batch(4))
        soft = net.forward_soft(*batch(4))
    assert out["route"].tolist() == [LIDAR_INDEX] * 4 and out["route2"].tolist() == [0] * 4
    torch.testing.assert_close(out["gate"], soft["gate"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["steer"], soft["steer"], rtol=1e-5, atol=1e-6)
    assert (out["gate"][:, 1:3] == 0).all() and torch.allclose(out["gate"].sum(1), torch.ones(4))


def test_top2_with_one_dominant_choice_is_mmen_with_the_same_weights() -> None:
    """It differs from MMEN only in the choice rule: a second weight of ~0 gives MMEN's steering."""
    torch.manual_seed(0)
    mmen = biased(create_network("mmen").eval(), [1e4, 0.0, 0.0, 0.0])
    top2 = create_network("mmen_top2").eval()
    top2.load_state_dict(mmen.state_dict())
    with torch.no_grad():
        want, got = mmen.forward_aux(*batch(3)), top2.forward_aux(*batch(3))
    assert got["route"].tolist() == want["route"].tolist() == [0, 0, 0]
    torch.testing.assert_close(got["steer"], want["steer"], rtol=1e-5, atol=1e-6)


def test_top2_runs_each_expert_once_on_the_samples_that_chose_it_and_matches_per_sample() -> None:
    net = create_network("mmen_top2").eval()
    cams, lidar = batch(5, seed=1)
    route = torch.tensor([[3, 0], [1, 2], [0, 1], [3, 2], [2, 3]])
    calls = count_calls(net, MMEN_PARTS)
    with torch.no_grad():
        mixed = net.forward_aux(cams, lidar, route=route)
    assert calls["main_gate"] == [5]
    assert calls["lidar_gate"] == calls["lidar_expert"] == [3]
    assert calls["cam_experts.0"] == [2] and calls["cam_experts.1"] == [2] and calls["cam_experts.2"] == [3]
    assert torch.isnan(mixed["g_l"]).tolist() == [False, True, True, False, False]
    with torch.no_grad():
        single = torch.cat([net.forward_aux(cams[i : i + 1], lidar[i : i + 1], route=route[i : i + 1])["steer"]
                            for i in range(5)])
    torch.testing.assert_close(mixed["steer"], single, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bias", [[0.0, 0.0, 0.0, 5.0], [2.0, 1.0, -1.0, 0.0]])
def test_top2_follows_its_gate_and_splits_the_weight_between_the_two_largest(bias: list[float]) -> None:
    net = biased(create_network("mmen_top2").eval(), bias)
    with torch.no_grad():
        out = net.forward_aux(*batch(4))
    top = out["gate_logits"].topk(2, 1).indices
    assert out["route"].tolist() == top[:, 0].tolist() and out["route2"].tolist() == top[:, 1].tolist()
    assert ((out["gate"] > 0).sum(1) == 2).all() and torch.allclose(out["gate"].sum(1), torch.ones(4))
    assert (out["gate"].gather(1, top[:, :1]) >= out["gate"].gather(1, top[:, 1:])).all()
