"""The networks ready to time: as written or rewritten on PyTorch (:class:`TorchRunners`), or exported to
ONNX and run on ONNX Runtime (:class:`OnnxRunners`); each gives a no-argument callable per timing."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch

from mmx_bench.bench.inputs import random_batch
from mmx_bench.nets import create_network
from mmx_bench.nets.inference import InferenceOptions, optimize_for_inference
from mmx_bench.sensors import SENSOR_NAMES

ONNX_TOLERANCE = 1e-4  # largest |steering| difference allowed between an exported graph and its eager network


def call(net: torch.nn.Module, cams: torch.Tensor, lidar: torch.Tensor,
         route: torch.Tensor | None = None) -> Callable[[], object]:
    if route is None:
        return lambda: net(cams, lidar)
    return lambda: net.forward_aux(cams, lidar, route=route)


class TorchRunners:
    """The networks as written or rewritten (``opts``), one instance per network id; MMEN's mixed batch runs
    the (trained) ``mixed_net``."""

    def __init__(self, opts: InferenceOptions | None, mixed_net: torch.nn.Module) -> None:
        self.prepare = (lambda m: m.eval()) if opts is None else (lambda m: optimize_for_inference(m, opts))
        self.nets: dict[str, torch.nn.Module] = {}
        self.trained = self.prepare(mixed_net)

    def call(self, network: str, cams: torch.Tensor, lidar: torch.Tensor, route: torch.Tensor | None,
             trained: bool = False) -> Callable[[], object]:
        if not trained and network not in self.nets:
            self.nets[network] = self.prepare(create_network(network))
        return call(self.trained if trained else self.nets[network], cams, lidar, route)


class OnnxRunners:
    """The networks exported to ``folder`` and run on ONNX Runtime (2 intra-op threads unless set otherwise).

    Each export is checked against its eager network on a random batch before it is timed: a graph whose
    steering differs by more than ``ONNX_TOLERANCE`` is refused, so a wrong export never shows up as fast.
    """

    def __init__(self, folder: Path, mixed_net: torch.nn.Module, threads: int | None = None) -> None:
        self.folder, self.threads = folder, threads or torch.get_num_threads()
        self.runners: dict[str, object] = {}
        self.trained = self._export("mmen-trained", mixed_net.eval())

    def _export(self, name: str, net: torch.nn.Module) -> object:
        from mmx_bench import deploy

        print(f"bench: exporting {name} to ONNX", flush=True)
        paths = deploy.export_network(net, self.folder, name)
        runner = deploy.OrtMMEN(paths, self.threads) if len(paths) > 1 else deploy.OrtNetwork(paths[name], self.threads)
        check_export(name, net, runner)
        return runner

    def call(self, network: str, cams: torch.Tensor, lidar: torch.Tensor, route: torch.Tensor | None,
             trained: bool = False) -> Callable[[], object]:
        if trained or network == "mmen":  # a route costs the same whatever the weights: one export of MMEN
            runner = self.trained
        else:
            if network not in self.runners:
                self.runners[network] = self._export(network, create_network(network).eval())
            runner = self.runners[network]
        c, x = cams.numpy(), lidar.numpy()
        if route is None:
            return lambda: runner(c, x)
        r = route.numpy()
        return lambda: runner(c, x, r)


def check_export(name: str, net: torch.nn.Module, runner: object, batch: int = 8) -> float:
    """The largest steering difference between ``runner`` (ONNX Runtime) and ``net`` (eager) on a random batch,
    on every route for MMEN; raises ``RuntimeError`` above ``ONNX_TOLERANCE``."""
    from mmx_bench.deploy import OrtMMEN

    cams, lidar = random_batch(batch, seed=2)
    worst = 0.0
    with torch.inference_mode():
        if isinstance(runner, OrtMMEN):
            routes = [None, *(torch.full((batch,), r, dtype=torch.long) for r in range(len(SENSOR_NAMES)))]
            for route in routes:
                want = net.forward_aux(cams, lidar, route=route)["steer"].numpy()
                got = runner(cams.numpy(), lidar.numpy(), None if route is None else route.numpy())["steer"]
                worst = max(worst, float(abs(got.reshape(-1) - want.reshape(-1)).max()))
        else:
            want = net(cams, lidar).numpy()
            worst = float(abs(runner(cams.numpy(), lidar.numpy()).reshape(-1) - want.reshape(-1)).max())
    if not worst <= ONNX_TOLERANCE:
        raise RuntimeError(f"bench: {name} on ONNX Runtime differs from eager by {worst:.3g} (> {ONNX_TOLERANCE})")
    return worst
