"""What every network shares: the raw-batch interface, input checks, the head, the registry.

Every network takes the raw batch of docs/design.md section 1, ``cams uint8 [B, 3, 3, 120, 192]``
and ``lidar float [B, 2, 16, 450]``, and normalises inside, so failure masks (zeros in the
raw input) mean the same to every network. ``forward`` returns the steering ``[B]``;
``forward_aux`` also returns what the figures and gate metrics need (gate outputs, routes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from mmx_bench.sensors import CAMS_SHAPE, LIDAR_INDEX, LIDAR_SHAPE

HEAD_HIDDEN = 64  # the paper gives no head sizes; 64 keeps every head at 0.1-0.25% of its network's FLOPs


def check_inputs(cams: torch.Tensor, lidar: torch.Tensor) -> None:
    """Refuse a wrong shape or dtype with a message naming the expected layout."""
    if not isinstance(cams, torch.Tensor) or cams.dim() != 5 or tuple(cams.shape[1:]) != CAMS_SHAPE:
        got = tuple(cams.shape) if isinstance(cams, torch.Tensor) else type(cams).__name__
        want = ", ".join(map(str, CAMS_SHAPE))
        raise ValueError(f"cams: got shape {got}, expected [B, {want}] (B, camera, RGB, H, W)")
    if cams.dtype != torch.uint8:
        raise ValueError(f"cams: got dtype {cams.dtype}, expected torch.uint8 (raw pixels; networks normalise inside)")
    if not isinstance(lidar, torch.Tensor) or lidar.dim() != 4 or tuple(lidar.shape[1:]) != LIDAR_SHAPE:
        got = tuple(lidar.shape) if isinstance(lidar, torch.Tensor) else type(lidar).__name__
        want = ", ".join(map(str, LIDAR_SHAPE))
        raise ValueError(f"lidar: got shape {got}, expected [B, {want}] (B, range/reflectivity, ring, column)")
    if not lidar.is_floating_point():
        raise ValueError(f"lidar: got dtype {lidar.dtype}, expected a floating dtype (values in [0, 1])")
    if cams.shape[0] != lidar.shape[0]:
        raise ValueError(f"batch sizes differ: cams has {cams.shape[0]} samples, lidar {lidar.shape[0]}")


def read_inputs(cams: torch.Tensor, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`check_inputs`, then the LiDAR as float with every non-finite value read as "no return"
    (0, as a disabled sensor reads; docs/design.md section 8c), and how many there were per sample
    (``int64 [B]``, the networks' ``nonfinite`` output): a NaN never decides a route or reaches a loss.
    Cameras are uint8 and cannot hold one."""
    check_inputs(cams, lidar)
    lidar, nonfinite = finite_lidar(lidar)
    return cams, lidar, nonfinite


def finite_lidar(lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The scan as float with non-finite values read as 0, and their count per sample (``int64 [B]``)."""
    lidar = lidar.float()
    bad = ~torch.isfinite(lidar)
    return lidar.masked_fill(bad, 0.0), bad.flatten(1).sum(1)


def pixels(x: torch.Tensor) -> torch.Tensor:
    """Raw ``uint8`` camera pixels as float in [0, 1] (the one place that converts them); zeros stay zeros."""
    return x.float().div_(255.0)


def camera_input(cams: torch.Tensor, i: int) -> torch.Tensor:
    """Camera ``i`` of the raw batch as float in [0, 1]; a disabled camera stays exactly zero."""
    return pixels(cams[:, i])


class RawCameraExtractors(nn.Module):
    """Marker for a module that maps the raw ``uint8 [B, 3, 3, H, W]`` cams to ``[B, 3, F]`` itself.

    The inference copies of :mod:`mmx_bench.nets.inference` run the three per-camera extractors
    as one grouped call on the raw pixels; :func:`per_camera` hands such a module the raw batch.
    """


def per_camera(extractors: nn.Module, cams: torch.Tensor) -> torch.Tensor:
    """Camera ``i`` through ``extractors[i]``, features stacked to ``[B, 3, F]``."""
    if isinstance(extractors, RawCameraExtractors):
        return extractors(cams)
    return torch.stack([ex(camera_input(cams, i)) for i, ex in enumerate(extractors)], 1)


class Head(nn.Module):
    """The fully-connected network F that maps a feature to the steering command."""

    def __init__(self, in_dim: int, hidden: int = HEAD_HIDDEN) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


class SteeringNet(nn.Module):
    """Base class: subclasses implement ``forward_aux`` returning at least ``{"steer": [B]}``."""

    def forward(self, cams: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        return self.forward_aux(cams, lidar)["steer"]

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def forward_train(self, cams: torch.Tensor, lidar: torch.Tensor, generator: torch.Generator,
                      relaxation: str = "none") -> dict[str, torch.Tensor]:
        """The outputs a training step learns from; ``forward_aux`` unless the network trains otherwise
        (Sensor Dropout drops sensor subsets drawn from ``generator``; MMEN's ``relaxation="soft"``
        trains its main gate jointly). Validation and test always use ``forward_aux``."""
        return self.forward_aux(cams, lidar)


# --- the registry (timm style): one place lists every network ------------------------
@dataclass(frozen=True)
class FlopRow:
    """One row of the paper's Table III: a network, or one route of MMEN."""

    id: str
    paper_row: str
    paper_mflops: float | None  # None: a row beyond the paper (no number to compare with)
    route: int | tuple[int, ...] | None = None  # MMEN only: the sensor index (top-k: indices) forced as the choice

    @property
    def key(self) -> str:
        """The route's kind as metric names spell it (``flops_paper_<key>``): "" for a whole network,
        ``lidar`` / ``camera`` for MMEN's routes, ``lidar_camera`` / ``cameras`` for a top-2 pair."""
        if self.route is None:
            return ""
        if isinstance(self.route, int):
            return "lidar" if self.route == LIDAR_INDEX else "camera"
        return "lidar_camera" if LIDAR_INDEX in self.route else "cameras"

    def route_tensor(self, batch: int) -> torch.Tensor | None:
        """The forced route for a batch: ``[B]`` (MMEN) or ``[B, k]`` (top-k), None for a whole network."""
        if self.route is None:
            return None
        r = torch.tensor(self.route, dtype=torch.long)
        return (r.expand(batch) if r.dim() == 0 else r.expand(batch, -1)).contiguous()


@dataclass(frozen=True)
class NetworkSpec:
    id: str
    cls: Callable[..., nn.Module]
    stage: str  # the training stage that produces it (docs/design.md section 5), or end_to_end
    multimodal: bool  # evaluated under failure cases 1-5 (else only case 0)
    rows: tuple[FlopRow, ...]
    summary: str
    gate: bool = False  # a gate of MMEN (G^L, G^M) trained on its own: outputs gate logits, no steering

    @property
    def stage_file(self) -> str:
        """The stage (experiments/stages/<name>.yaml) whose checkpoint holds this network's final weights."""
        return self.id if self.stage == "end_to_end" else self.stage


_REGISTRY: dict[str, NetworkSpec] = {}


def register_network(
    id: str,
    *,
    stage: str = "end_to_end",
    multimodal: bool = False,
    paper_row: str | None = None,
    paper_mflops: float | None = None,
    rows: tuple[FlopRow, ...] = (),
    gate: bool = False,
) -> Callable[[type[nn.Module]], type[nn.Module]]:
    """Class decorator adding a network (or, with ``gate``, a gate trained by its own stage) to the registry
    under ``id``."""
    if paper_row is not None and paper_mflops is not None:
        rows = (FlopRow(id, paper_row, paper_mflops), *rows)

    def wrap(cls: type[nn.Module]) -> type[nn.Module]:
        if id in _REGISTRY:
            raise ValueError(f"network id {id!r} registered twice")
        summary = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        _REGISTRY[id] = NetworkSpec(id, cls, stage, multimodal, rows, summary, gate)
        return cls

    return wrap


def list_networks(gates: bool = False) -> list[str]:
    """The steering networks' ids in registry order; with ``gates``, the separately trained gates too."""
    return [i for i, spec in _REGISTRY.items() if gates or not spec.gate]


def network_spec(id: str) -> NetworkSpec:
    if id not in _REGISTRY:
        raise ValueError(f"unknown network {id!r}: expected one of {list_networks(gates=True)}")
    return _REGISTRY[id]


def create_network(id: str, **kwargs: object) -> nn.Module:
    return network_spec(id).cls(**kwargs)


def flop_rows() -> list[tuple[FlopRow, NetworkSpec]]:
    """Every Table III row, in registry order."""
    return [(row, spec) for spec in _REGISTRY.values() for row in spec.rows]
