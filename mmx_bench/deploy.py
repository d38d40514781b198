"""The networks on a deployment runtime: ONNX export and ONNX Runtime sessions.

A robot does not run its steering network through PyTorch's Python dispatcher: it exports
the network and runs it on a runtime built for small-batch latency. Every registered network
but MMEN exports whole (``cams``, ``lidar`` -> ``steer``). MMEN exports as its parts, because
its routing is a decision on values that a static graph cannot take:

- ``main_gate``: ``cams``, ``lidar`` -> ``logits`` (every sample);
- ``route_lidar``: ``lidar`` -> ``steer``, ``g_l`` (G^L, the crop at g_L, the LiDAR expert, the head);
- ``route_<camera>``: that camera's ``uint8 [B, 3, H, W]`` image -> ``steer``.

:class:`OrtMMEN` routes between the sessions in Python, as a deployment would: the main gate on
the whole batch, then each chosen route once on its samples. Every graph reads a non-finite
LiDAR value as 0 like the eager networks (``nets.base.finite_lidar``), and the crop at g_L is a
gather of each sample's 150 columns (``sensors.crop_lidar`` while exporting), so one graph serves
every batch size and every crop. The exporter is ``torch.onnx.export(dynamo=True)``: the older
TorchScript exporter gave wrong steering for these networks (up to 0.2 off, seen with torch 2.13).
"""

from __future__ import annotations

import logging
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from mmx_bench.io import atomic_write_bytes
from mmx_bench.nets.base import finite_lidar, read_inputs
from mmx_bench.sensors import CAMS_SHAPE, LIDAR_INDEX, LIDAR_SHAPE, N_CAMS, SENSOR_NAMES

if TYPE_CHECKING:
    from onnxruntime import InferenceSession

MAX_BATCH = 4096


# --- the exported graphs -------------------------------------------------------------------
class _MainGate(nn.Module):
    def __init__(self, mmen: nn.Module) -> None:
        super().__init__()
        self.mmen = mmen

    def forward(self, cams: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        cams, lidar, _ = read_inputs(cams, lidar)
        return self.mmen.main_gate(cams, lidar)


class _LidarRoute(nn.Module):
    def __init__(self, mmen: nn.Module) -> None:
        super().__init__()
        self.mmen = mmen

    def forward(self, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v, g_l = self.mmen.lidar_feature(finite_lidar(lidar)[0])
        route = torch.full_like(g_l, LIDAR_INDEX, dtype=torch.long)
        return self.mmen.route_head(v, route), g_l


class _CameraRoute(nn.Module):
    def __init__(self, mmen: nn.Module, r: int) -> None:
        super().__init__()
        self.mmen, self.r = mmen, r

    def forward(self, cam: torch.Tensor) -> torch.Tensor:
        v = self.mmen.camera_feature(self.r, cam)
        route = torch.full((v.shape[0],), self.r, dtype=torch.long, device=v.device)
        return self.mmen.route_head(v, route)


def export_graph(module: nn.Module, args: tuple[torch.Tensor, ...], path: Path, inputs: tuple[str, ...],
                 outputs: tuple[str, ...]) -> Path:
    """Export ``module`` (eval mode) with a dynamic batch to ``path`` (written whole or not at all)."""
    module = module.eval()
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    with tempfile.TemporaryDirectory(prefix="mmx-onnx-") as tmp, warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's notes on torchvision ops and renamed dims
        quiet.setLevel(logging.ERROR)
        try:
            torch.onnx.export(module, args, f"{tmp}/graph.onnx", dynamo=True, input_names=list(inputs),
                              output_names=list(outputs), dynamic_shapes={n: {0: batch} for n in inputs},
                              verbose=False, external_data=False)
        finally:
            quiet.setLevel(level)
        atomic_write_bytes(path, Path(f"{tmp}/graph.onnx").read_bytes())
    return path


def mmen_part_names() -> tuple[str, ...]:
    return ("main_gate", "route_lidar", *(f"route_{SENSOR_NAMES[r]}" for r in range(N_CAMS)))


# Not exported: top-2 mixes two experts' features before the head, so its routes are not MMEN's
# self-contained parts (route -> steering); running it in Python between sessions is not built.
NOT_EXPORTED = {"mmen_top2": "top-2 mixes two experts' features before the head (no per-route parts)"}


def exports(network: str) -> bool:
    """Whether :func:`export_network` exports the registered network ``network``."""
    return network not in NOT_EXPORTED


def export_network(net: nn.Module, folder: Path, name: str) -> dict[str, Path]:
    """Export a network into ``folder``: ``<name>.onnx``, or MMEN's parts ``<name>.<part>.onnx``."""
    from mmx_bench.nets.experts import MMEN
    from mmx_bench.nets.topk import MMENTop2

    if isinstance(net, MMENTop2):
        raise NotImplementedError(f"{name}: no ONNX export: {NOT_EXPORTED['mmen_top2']}")
    cams = torch.randint(0, 256, (2, *CAMS_SHAPE), dtype=torch.uint8)
    lidar = torch.rand(2, *LIDAR_SHAPE)
    net = net.eval()
    if not isinstance(net, MMEN):
        return {name: export_graph(net, (cams, lidar), folder / f"{name}.onnx", ("cams", "lidar"), ("steer",))}
    out = {"main_gate": export_graph(_MainGate(net), (cams, lidar), folder / f"{name}.main_gate.onnx",
                                     ("cams", "lidar"), ("logits",)),
           "route_lidar": export_graph(_LidarRoute(net), (lidar,), folder / f"{name}.route_lidar.onnx",
                                       ("lidar",), ("steer", "g_l"))}
    for r in range(N_CAMS):
        part = f"route_{SENSOR_NAMES[r]}"
        out[part] = export_graph(_CameraRoute(net, r), (cams[:, r].contiguous(),), folder / f"{name}.{part}.onnx",
                                 ("cam",), ("steer",))
    return out


# --- running them ----------------------------------------------------------------------------
def ort_session(path: Path, threads: int = 2) -> InferenceSession:
    """A CPU execution provider session with ``threads`` intra-op threads (one inter-op), not spinning.

    ONNX Runtime's intra-op threads spin for a while after each run by default. MMEN runs two sessions
    back to back (the main gate, then a route), and the first one's spinning threads took the cores from
    the second: the LiDAR route at batch 1 took twice as long (6.6-7.5 ms vs 3.1-3.3 ms, seen on 2 cores).
    Every session is made the same way, so the benchmark's ratios compare like with like."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3  # errors only
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class OrtNetwork:
    """A whole exported network: ``(cams uint8, lidar float32)`` numpy batch -> steering ``[B]``."""

    def __init__(self, path: Path, threads: int = 2) -> None:
        self.session = ort_session(path, threads)

    def __call__(self, cams: np.ndarray, lidar: np.ndarray) -> np.ndarray:
        return self.session.run(None, {"cams": cams, "lidar": lidar})[0]


class OrtMMEN:
    """MMEN on ONNX Runtime: the main gate's session, then each chosen route's session on its samples."""

    def __init__(self, parts: dict[str, Path], threads: int = 2) -> None:
        missing = set(mmen_part_names()) - set(parts)
        if missing:
            raise ValueError(f"OrtMMEN: parts {sorted(missing)} missing (expected {', '.join(mmen_part_names())})")
        self.gate = ort_session(parts["main_gate"], threads)
        self.routes = [ort_session(parts[f"route_{SENSOR_NAMES[r]}"], threads) for r in range(N_CAMS)]
        self.routes.append(ort_session(parts["route_lidar"], threads))

    def _route(self, r: int, cams: np.ndarray, lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        if r == LIDAR_INDEX:
            steer, g_l = self.routes[LIDAR_INDEX].run(None, {"lidar": lidar})
            return steer, g_l
        return self.routes[r].run(None, {"cam": np.ascontiguousarray(cams[:, r])})[0], None

    def __call__(self, cams: np.ndarray, lidar: np.ndarray, route: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Steering, route and g_L (NaN where G^L did not run) of a raw numpy batch; ``route`` forces the routes
        (the main gate still runs, as in the eager ``forward_aux``)."""
        logits = self.gate.run(None, {"cams": cams, "lidar": lidar})[0]
        if route is None:
            route = logits.argmax(1)
        b = len(lidar)
        g_l = np.full(b, np.nan, dtype=np.float32)
        routes = np.unique(route)
        if len(routes) == 1:  # every sample takes one route (always so at batch 1): no gather, no scatter
            steer, g = self._route(int(routes[0]), cams, lidar)
            return {"steer": steer, "route": route, "gate_logits": logits, "g_l": g if g is not None else g_l}
        steer = np.empty(b, dtype=np.float32)
        for r in routes:
            idx = np.flatnonzero(route == r)
            steer[idx], g = self._route(int(r), cams[idx], lidar[idx])
            if g is not None:
                g_l[idx] = g
        return {"steer": steer, "route": route, "gate_logits": logits, "g_l": g_l}
