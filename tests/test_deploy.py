"""ONNX export and ONNX Runtime: the exported graphs compute what the eager networks compute."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from mmx_bench import deploy
from mmx_bench.bench.inputs import random_batch
from mmx_bench.bench.runners import check_export
from mmx_bench.nets import create_network
from mmx_bench.sensors import LIDAR_COLS, LIDAR_INDEX, WINDOW, crop_lidar, crop_start


class _Crop(nn.Module):
    def forward(self, lidar: torch.Tensor, g_l: torch.Tensor) -> torch.Tensor:
        return crop_lidar(lidar, g_l)


def test_the_exported_crop_slices_each_sample_at_its_own_g_l(tmp_path: Path) -> None:
    path = deploy.export_graph(_Crop(), (torch.rand(2, 2, 16, LIDAR_COLS), torch.zeros(2)), tmp_path / "crop.onnx",
                               ("lidar", "g_l"), ("crop",))
    session = deploy.ort_session(path, threads=1)
    g = torch.Generator().manual_seed(0)
    g_l = torch.cat([torch.tensor([-1.0, 1.0, float("nan"), 0.33]), torch.rand(12, generator=g) * 2 - 1])
    lidar = torch.rand(len(g_l), 2, 16, LIDAR_COLS, generator=g)
    assert crop_start(g_l).unique().numel() > 8  # the samples really crop at different columns
    got = session.run(None, {"lidar": lidar.numpy(), "g_l": g_l.numpy()})[0]
    assert got.shape == (len(g_l), 2, 16, WINDOW)
    np.testing.assert_array_equal(got, crop_lidar(lidar, g_l).numpy())
    one = session.run(None, {"lidar": lidar[:1].numpy(), "g_l": g_l[:1].numpy()})[0]  # the batch-1 view, eager
    np.testing.assert_array_equal(one, crop_lidar(lidar[:1], g_l[:1]).numpy())


class _FakeSession:
    """Stands in for an ONNX Runtime session: returns a constant per route, records the batch it got."""

    def __init__(self, value: float, outputs: int = 1) -> None:
        self.value, self.outputs = value, outputs
        self.seen: list[int] = []

    def run(self, _names: object, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        b = len(next(iter(feeds.values())))
        self.seen.append(b)
        out = [np.full(b, self.value, dtype=np.float32)]
        return out + [np.full(b, 0.5, dtype=np.float32)] * (self.outputs - 1)


def _fake_mmen(gate_route: np.ndarray) -> deploy.OrtMMEN:
    m = deploy.OrtMMEN.__new__(deploy.OrtMMEN)
    logits = np.eye(4, dtype=np.float32)[gate_route]
    m.gate = type("Gate", (), {"run": lambda self, _n, feeds: [logits[: len(feeds["lidar"])]]})()
    m.routes = [_FakeSession(10.0), _FakeSession(11.0), _FakeSession(12.0), _FakeSession(13.0, outputs=2)]
    return m


def test_ort_mmen_runs_each_chosen_route_once_on_its_samples_and_scatters_back() -> None:
    route = np.array([3, 0, 3, 2, 1, 3])
    m = _fake_mmen(route)
    cams, lidar = (t.numpy() for t in random_batch(6))
    out = m(cams, lidar)
    np.testing.assert_array_equal(out["route"], route)
    np.testing.assert_array_equal(out["steer"], [13, 10, 13, 12, 11, 13])
    assert np.isnan(out["g_l"][[1, 3, 4]]).all() and (out["g_l"][[0, 2, 5]] == 0.5).all()  # G^L ran on LiDAR only
    assert [s.seen for s in m.routes] == [[1], [1], [1], [3]]
    forced = m(cams, lidar, np.full(6, LIDAR_INDEX))  # a forced route: one call on the whole batch
    assert m.routes[LIDAR_INDEX].seen[-1] == 6 and (forced["steer"] == 13).all()


def test_ort_mmen_refuses_missing_parts(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="route_lidar"):
        deploy.OrtMMEN({"main_gate": tmp_path / "g.onnx"})


@pytest.mark.slow
def test_mmen_parts_on_onnx_runtime_equal_eager_on_every_route_and_read_nan_as_no_return(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = create_network("mmen").eval()
    with torch.no_grad():  # a gate that mixes its routes on random inputs
        net.main_gate.fc.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 0.0]))
        net.main_gate.fc.weight.mul_(200.0)
    runner = deploy.OrtMMEN(deploy.export_network(net, tmp_path, "mmen"), threads=1)
    assert check_export("mmen", net, runner) <= 1e-4  # the gate's routes and each route forced
    cams, lidar = random_batch(6, seed=5)
    lidar[0, :, 2:5, 100:140] = float("nan")
    lidar[1, 0, 0, 0] = float("inf")
    with torch.inference_mode():
        want = net.forward_aux(cams, lidar, route=torch.full((6,), LIDAR_INDEX))
    got = runner(cams.numpy(), lidar.numpy(), np.full(6, LIDAR_INDEX))
    assert np.isfinite(got["steer"]).all()
    np.testing.assert_allclose(got["steer"], want["steer"].numpy().reshape(-1), atol=1e-4)
    np.testing.assert_allclose(got["g_l"], want["g_l"].numpy(), atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("network", ["lidar_gating"])  # the crop inside a whole graph
def test_whole_networks_on_onnx_runtime_equal_eager(network: str, tmp_path: Path) -> None:
    net = create_network(network).eval()
    runner = deploy.OrtNetwork(deploy.export_network(net, tmp_path, network)[network], threads=1)
    assert check_export(network, net, runner) <= 1e-4
    assert len(runner(*(t.numpy() for t in random_batch(1)))) == 1  # one graph serves batch 1 too
