"""Every registered network: forward on the raw batch, input checks, MMEN's conditional routing."""

import pytest
import torch

from mmx_bench.config import STAGE_DIRS, list_stages, load_stage
from mmx_bench.nets import SteeringNet, create_network, list_networks, network_spec
from mmx_bench.nets.base import check_inputs
from mmx_bench.nets.fusion import sample_sensor_subsets
from mmx_bench.sensors import CAMS_SHAPE, LIDAR_INDEX, LIDAR_SHAPE


def batch(b: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cams = torch.randint(0, 256, (b, *CAMS_SHAPE), dtype=torch.uint8, generator=g)
    return cams, torch.rand(b, *LIDAR_SHAPE, generator=g)


@pytest.mark.parametrize("nid", list_networks())
def test_forward_gives_one_finite_steer_per_sample(nid: str) -> None:
    net = create_network(nid).eval()
    with torch.no_grad():
        out = net(*batch())
    assert out.shape == (3,) and torch.isfinite(out).all()


@pytest.mark.parametrize("nid", list_networks())
def test_training_step_reaches_every_trainable_parameter(nid: str) -> None:
    torch.manual_seed(0)
    net = create_network(nid).train()
    net(*batch(4)).pow(2).sum().backward()
    # MMEN (and its top-2) trains only the experts its gate routes to; everyone else trains every parameter.
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    if nid in ("mmen", "mmen_top2"):
        assert all(n.startswith(("main_gate.", "lidar_gate.", "lidar_expert.", "cam_experts.")) for n in missing)
        assert not any(n.startswith("head.") for n in missing)
    else:
        assert missing == []


def test_wrong_shape_names_the_expected_shape() -> None:
    cams, lidar = batch()
    with pytest.raises(ValueError, match=r"cams: got shape \(3, 3, 120, 192\), expected \[B, 3, 3, 120, 192\]"):
        check_inputs(cams[:, 0], lidar)
    with pytest.raises(ValueError, match=r"lidar: got shape \(3, 2, 16, 449\), expected \[B, 2, 16, 450\]"):
        create_network("lidar_only")(cams, lidar[..., :449])
    with pytest.raises(ValueError, match=r"cams: got dtype torch\.float32, expected torch\.uint8"):
        create_network("baseline")(cams.float(), lidar)
    with pytest.raises(ValueError, match="batch sizes differ"):
        create_network("mmen")(cams[:2], lidar)


def test_unknown_network_is_refused_with_the_known_ids() -> None:
    with pytest.raises(ValueError, match=r"unknown network 'nope': expected one of \['lidar_only'"):
        create_network("nope")


def count_calls(net: torch.nn.Module, names: list[str]) -> dict[str, list[int]]:
    calls: dict[str, list[int]] = {n: [] for n in names}
    for n in names:
        net.get_submodule(n).register_forward_hook(lambda m, i, o, n=n: calls[n].append(i[-1].shape[0]))
    return calls


MMEN_PARTS = ["main_gate", "lidar_gate", "lidar_expert", "cam_experts.0", "cam_experts.1", "cam_experts.2"]


@pytest.mark.parametrize("route", [0, 1, 2, LIDAR_INDEX])
def test_mmen_runs_only_the_selected_expert(route: int) -> None:
    net = create_network("mmen").eval()
    calls = count_calls(net, MMEN_PARTS)
    cams, lidar = batch(5)
    with torch.no_grad():
        out = net.forward_aux(cams, lidar, route=torch.full((5,), route))
    assert calls["main_gate"] == [5]  # the main gate runs on every sample
    expected = {"lidar_gate": [5] if route == LIDAR_INDEX else [], "lidar_expert": [5] if route == LIDAR_INDEX else []}
    expected |= {f"cam_experts.{i}": [5] if route == i else [] for i in range(3)}
    assert {k: v for k, v in calls.items() if k != "main_gate"} == expected
    assert torch.isnan(out["g_l"]).all() == (route != LIDAR_INDEX)


def test_mmen_mixed_batch_runs_each_expert_once_on_its_sub_batch_and_matches_per_sample() -> None:
    net = create_network("mmen").eval()
    cams, lidar = batch(7, seed=1)
    route = torch.tensor([3, 0, 3, 2, 2, 3, 0])
    calls = count_calls(net, MMEN_PARTS)
    with torch.no_grad():
        mixed = net.forward_aux(cams, lidar, route=route)
    assert calls["lidar_gate"] == [3] and calls["lidar_expert"] == [3]
    assert calls["cam_experts.0"] == [2] and calls["cam_experts.1"] == [] and calls["cam_experts.2"] == [2]
    with torch.no_grad():
        single = torch.cat([net.forward_aux(cams[i : i + 1], lidar[i : i + 1], route=route[i : i + 1])["steer"]
                            for i in range(7)])
    torch.testing.assert_close(mixed["steer"], single, rtol=1e-5, atol=1e-6)


def test_mmen_follows_its_main_gate_when_not_forced() -> None:
    net = create_network("mmen").eval()
    with torch.no_grad():
        net.main_gate.fc.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1e4]))  # the gate always picks LiDAR
        out = net.forward_aux(*batch(4))
    assert out["route"].tolist() == [LIDAR_INDEX] * 4 and torch.isfinite(out["g_l"]).all()


def test_mmen_feature_for_a_camera_has_zero_gl_slot_and_one_hot_gate() -> None:
    net = create_network("mmen").eval()
    seen = []
    net.head.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    with torch.no_grad():
        net.forward_aux(*batch(2), route=torch.tensor([1, 3]))
    x = seen[0]
    assert x.shape == (2, 517)
    assert x[0, 512] == 0 and x[0, 513:].tolist() == [0, 1, 0, 0] and x[1, 513:].tolist() == [0, 0, 0, 1]
    assert -1 <= x[1, 512] <= 1


def test_lidar_gate_output_is_a_convex_combination_of_the_window_values() -> None:
    net = create_network("lidar_gating").eval()
    with torch.no_grad():
        logits, g = net.lidar_gate(torch.rand(6, *LIDAR_SHAPE))
    expected = (logits.softmax(-1) * torch.tensor([-1, -0.5, 0, 0.5, 1])).sum(-1)
    torch.testing.assert_close(g, expected)
    assert ((g >= -1) & (g <= 1)).all()


def test_main_gate_lidar_extractor_is_not_lidar_gate() -> None:
    net = create_network("mmen")
    assert net.main_gate.lidar is not net.lidar_gate.extractor
    assert {id(p) for p in net.main_gate.parameters()}.isdisjoint(id(p) for p in net.lidar_gate.parameters())


def test_sensor_dropout_subsets_are_nonempty_and_cover_all_15() -> None:
    keep = sample_sensor_subsets(3000, torch.Generator().manual_seed(0))
    assert (keep.sum(1) >= 1).all()
    codes = (keep * torch.tensor([1, 2, 4, 8])).sum(1).long()
    counts = torch.bincount(codes, minlength=16)
    assert counts[0] == 0 and (counts[1:] > 120).all()  # uniform: 200 expected each


def test_sensor_dropout_rescales_kept_blocks() -> None:
    net = create_network("sensor_dropout").eval()
    seen = []
    net.head.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    cams, lidar = batch(1)
    with torch.no_grad():
        net.forward_aux(cams, lidar, keep=torch.tensor([[1.0, 0, 0, 1]]))
    full, dropped = seen[0].view(4, 512), seen[1].view(4, 512)
    torch.testing.assert_close(dropped[0], 2 * full[0])
    assert (dropped[1:3] == 0).all()


@pytest.mark.parametrize("nid", list_networks())
def test_bf16_autocast_forward_works_on_a_mixed_batch(nid: str) -> None:
    """The cpu and paper profiles train and evaluate under bf16 autocast."""
    net = create_network(nid).eval()
    cams, lidar = batch(6)
    kwargs = {"route": torch.tensor([3, 0, 3, 1, 2, 3])} if nid == "mmen" else {}
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net.forward_aux(cams, lidar, **kwargs)
    assert out["steer"].shape == (6,) and torch.isfinite(out["steer"].float()).all()


@pytest.mark.parametrize("route", [0, LIDAR_INDEX])
def test_mmen_soft_relaxation_equals_the_routed_forward_when_the_gate_is_one_hot(route: int) -> None:
    """mmen_e2e trains through forward_soft; at a one-hot gate it must be the network it is tested as."""
    net = create_network("mmen").eval()
    with torch.no_grad():
        net.main_gate.fc.bias.copy_(torch.nn.functional.one_hot(torch.tensor(route), 4).float() * 1e4)
        soft = net.forward_soft(*batch(3))
        hard = net.forward_aux(*batch(3))
    assert hard["route"].tolist() == [route] * 3
    torch.testing.assert_close(soft["gate"], torch.nn.functional.one_hot(hard["route"], 4).float())
    torch.testing.assert_close(soft["steer"], hard["steer"], rtol=1e-5, atol=1e-6)


def test_mmen_soft_relaxation_runs_every_expert_and_reaches_the_main_gate() -> None:
    net = create_network("mmen").train()
    calls = count_calls(net, MMEN_PARTS)
    out = net.forward_soft(*batch(4))
    assert all(v == [4] for v in calls.values()), calls
    out["steer"].sum().backward()
    assert net.main_gate.fc.weight.grad is not None and net.main_gate.fc.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("nid", list_networks(gates=True))
def test_a_non_finite_lidar_value_reads_as_no_return_and_is_counted(nid: str) -> None:
    torch.manual_seed(0)
    net = create_network(nid).eval()
    cams = torch.randint(0, 256, (3, *CAMS_SHAPE), dtype=torch.uint8)
    lidar = torch.rand(3, *LIDAR_SHAPE)
    lidar[:, :, 2:6, 140:160] = 0.0  # the patch, read as no return
    dirty = lidar.clone()
    dirty[0, :, 2:6, 140:160] = float("nan")
    dirty[1, 0, 2:6, 140:160] = float("inf")
    dirty[2, 1, 3, 150] = -float("inf")
    with torch.no_grad():
        clean, out = net.forward_aux(cams, lidar), net.forward_aux(cams, dirty)
    assert out["nonfinite"].tolist() == [160, 80, 1] and clean["nonfinite"].tolist() == [0, 0, 0]
    for k, v in ((k, v) for k, v in out.items() if k != "nonfinite"):  # as if they were zeros: a NaN decides no route
        assert torch.equal(v, clean[k]) if not v.is_floating_point() else torch.allclose(v, clean[k], equal_nan=True), k
        assert not v.is_floating_point() or bool(torch.isfinite(v[~torch.isnan(clean[k])]).all()), k


@pytest.mark.parametrize("nid", list_networks())
def test_a_training_step_sees_forward_aux_unless_the_network_trains_otherwise(nid: str) -> None:
    """The stage module calls ``forward_train`` and knows no network class: Sensor Dropout drops sensor
    subsets there (drawn from the step's generator), MMEN relaxes its gate only when asked."""
    torch.manual_seed(0)
    net = create_network(nid).eval()
    cams, lidar = batch(4)
    with torch.no_grad():
        aux = net.forward_aux(cams, lidar)
        trained = net.forward_train(cams, lidar, torch.Generator().manual_seed(1))
        again = net.forward_train(cams, lidar, torch.Generator().manual_seed(1))
    torch.testing.assert_close(trained["steer"], again["steer"])  # the generator decides, nothing else
    if nid == "sensor_dropout":
        torch.testing.assert_close(trained["steer_full"], aux["steer"])
        assert not torch.allclose(trained["steer"], aux["steer"])
    else:
        torch.testing.assert_close(trained["steer"], aux["steer"])
    if nid.startswith("mmen"):
        with torch.no_grad():
            soft = net.forward_train(cams, lidar, torch.Generator(), relaxation="soft")
        assert "gate" in soft and "route" not in soft


@pytest.mark.parametrize("stage", [s for which in STAGE_DIRS for s in list_stages(which)])
def test_every_stage_trains_a_network_of_the_one_registry(stage: str) -> None:
    """Gates included: no stage builds its network by a path of its own."""
    spec = network_spec(load_stage(stage).network)
    net = create_network(spec.id)
    assert spec.gate == (not isinstance(net, SteeringNet)) and (spec.id in list_networks()) != spec.gate
    assert hasattr(net, "forward_aux")
