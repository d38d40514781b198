"""optimize_for_inference: an equivalent copy of every network (routing included), fewer operators."""

import pytest
import torch
from torch import nn

from mmx_bench.nets import create_network, list_networks
from mmx_bench.nets.inference import FusedExtractor, GroupedCameras, InferenceOptions, optimize_for_inference
from mmx_bench.sensors import CAMS_SHAPE, LIDAR_INDEX, LIDAR_SHAPE


def batch(b: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cams = torch.randint(0, 256, (b, *CAMS_SHAPE), dtype=torch.uint8, generator=g)
    return cams, torch.rand(b, *LIDAR_SHAPE, generator=g)


def trained_like(nid: str) -> nn.Module:
    """A network whose BatchNorm statistics are far from the identity, so folding is really tested."""
    torch.manual_seed(0)
    net = create_network(nid).eval()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.3, 3.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return net


def assert_same_outputs(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if a[k].is_floating_point():
            torch.testing.assert_close(b[k], a[k], rtol=1e-4, atol=1e-5, equal_nan=True, msg=k)
        else:
            assert torch.equal(a[k], b[k]), k


OPTIONS = [InferenceOptions(), InferenceOptions(presample=False, group_cameras=False),
           InferenceOptions(channels_last=True), InferenceOptions(onednn=False)]


# Every network with the default rewrite; the other option sets on one network of each pattern.
CASES = [(nid, OPTIONS[0]) for nid in list_networks()] + [
    (nid, o) for o in OPTIONS[1:] for nid in ("three_cameras", "lidar_only", "mmen")]


@pytest.mark.parametrize(("nid", "opts"), CASES, ids=[f"{n}-{o.label()}" for n, o in CASES])
def test_optimized_copy_matches_eager(nid: str, opts: InferenceOptions) -> None:
    net = trained_like(nid)
    fast = optimize_for_inference(net, opts)
    cams, lidar = batch(3)
    with torch.inference_mode():
        assert_same_outputs(net.forward_aux(cams, lidar), fast.forward_aux(cams, lidar))
        assert_same_outputs(net.forward_aux(cams[:1], lidar[:1]), fast.forward_aux(cams[:1], lidar[:1]))


@pytest.mark.parametrize("route", [[0, 0, 0, 0], [1], [2, 2], [LIDAR_INDEX] * 3, [3, 0, 3, 2, 1, 3]])
def test_optimized_mmen_matches_on_every_route_and_mix(route: list[int]) -> None:
    net = trained_like("mmen")
    fast = optimize_for_inference(net)
    cams, lidar = batch(len(route), seed=2)
    r = torch.tensor(route)
    with torch.inference_mode():
        assert_same_outputs(net.forward_aux(cams, lidar, route=r), fast.forward_aux(cams, lidar, route=r))


def test_optimized_mmen_follows_its_own_gate_like_eager() -> None:
    net = trained_like("mmen")
    cams, lidar = batch(8, seed=3)
    seen = []
    net.main_gate.fc.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    with torch.inference_mode():
        net.forward_aux(cams, lidar)
    x = seen[0]
    with torch.no_grad():  # a gate that looks at how samples differ, with wide margins: a mixed batch
        net.main_gate.fc.weight.normal_(generator=torch.Generator().manual_seed(0)).mul_(1e3)
        net.main_gate.fc.bias.copy_(-net.main_gate.fc.weight @ x.mean(0))
    fast = optimize_for_inference(net)
    with torch.inference_mode():
        a, b = net.forward_aux(cams, lidar), fast.forward_aux(cams, lidar)
    assert a["route"].unique().numel() > 1  # really a mixed batch
    assert torch.equal(a["route"], b["route"])
    torch.testing.assert_close(b["gate_logits"], a["gate_logits"], rtol=1e-4, atol=1e-2)  # logits ~1e3
    torch.testing.assert_close(b["steer"], a["steer"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(b["g_l"], a["g_l"], rtol=1e-4, atol=1e-5, equal_nan=True)


def test_the_rewrite_replaces_extractors_and_leaves_the_original_alone() -> None:
    net = create_network("mmen").eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    fast = optimize_for_inference(net)
    assert isinstance(fast.main_gate.cams, GroupedCameras)  # 3 camera gate extractors -> one grouped call
    assert isinstance(fast.lidar_expert, FusedExtractor) and isinstance(fast.cam_experts[0], FusedExtractor)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    # MMEN's own camera experts stay separate: only the routed one runs.
    assert len(fast.cam_experts) == 3
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert any(isinstance(m, nn.BatchNorm2d) for m in net.modules())


def test_grouped_fusion_networks_still_run_each_camera_through_its_own_expert() -> None:
    net = trained_like("baseline")
    fast = optimize_for_inference(net)
    assert isinstance(fast.features.cam_experts, GroupedCameras)
    cams, lidar = batch(2)
    swapped = cams[:, [2, 1, 0]]  # swapping the cameras must change the output (weights differ per camera)
    with torch.inference_mode():
        torch.testing.assert_close(fast(swapped, lidar), net(swapped, lidar), rtol=1e-4, atol=1e-5)
        assert not torch.allclose(fast(swapped, lidar), fast(cams, lidar))


def test_optimized_mmen_runs_the_main_gate_on_every_sample_and_experts_on_their_sub_batches() -> None:
    fast = optimize_for_inference(create_network("mmen"))
    calls: dict[str, list[int]] = {}
    for name in ["main_gate", "lidar_gate", "lidar_expert", "cam_experts.0", "cam_experts.1", "cam_experts.2"]:
        calls[name] = []
        fast.get_submodule(name).register_forward_hook(lambda m, i, o, n=name: calls[n].append(i[-1].shape[0]))
    cams, lidar = batch(6)
    with torch.inference_mode():
        fast.forward_aux(cams, lidar, route=torch.tensor([3, 0, 3, 2, 2, 3]))
    assert calls == {"main_gate": [6], "lidar_gate": [3], "lidar_expert": [3], "cam_experts.0": [1],
                     "cam_experts.1": [], "cam_experts.2": [2]}


def test_the_onednn_option_runs_fused_conv_relu_calls_and_no_separate_relu() -> None:
    from torch.profiler import ProfilerActivity, profile

    net = optimize_for_inference(trained_like("lidar_only"), InferenceOptions(onednn=True))
    with torch.inference_mode(), profile(activities=[ProfilerActivity.CPU]) as prof:
        net(*batch(1))
    ops = {e.key: e.count for e in prof.key_averages()}
    assert ops.get("mkldnn::_convolution_pointwise") == 5  # the LiDAR_full expert's five conv layers
    assert ops.get("aten::relu_") == 1 and "aten::_slow_conv2d_forward" not in ops  # the head's ReLU only
