"""Gating networks: the soft gate of the training stages and the paper's G^L and G^M."""

from __future__ import annotations

import torch
from torch import nn

from mmx_bench.nets.base import per_camera, read_inputs, register_network
from mmx_bench.nets.extractors import CAMERA_GATE, LIDAR_GATE, Extractor
from mmx_bench.sensors import N_CAMS, WINDOW_R

GATE_HIDDEN = 64


class GateMLP(nn.Module):
    """The "fully-connected network that realizes the gating mechanism" on expert features.

    Used by stages 1.1 and 2.1 (on their experts' features) and by NetGated; returns logits.
    """

    def __init__(self, in_dim: int, n_experts: int, hidden: int = GATE_HIDDEN) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, n_experts))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


def window_gate_value(logits: torch.Tensor) -> torch.Tensor:
    """g_L = sum_i softmax(o)_i r_i over the five LiDAR windows, in [-1, 1] (docs/design.md section 3)."""
    r = torch.tensor(WINDOW_R, dtype=torch.float32, device=logits.device)
    return (logits.softmax(-1) * r).sum(-1)


@register_network("lidar_gate", stage="s12", gate=True)
class LidarGate(nn.Module):
    """G^L: the appendix's LiDAR gating extractor and an FC layer to 5 window logits.

    g_L = sum_i softmax(o)_i r_i with r = [-1, -0.5, 0, 0.5, 1] (docs/design.md section 3), so the
    distillation of step 1.2 matches a 5-way distribution and g_L lies in [-1, 1].
    """

    def __init__(self) -> None:
        super().__init__()
        self.extractor = Extractor(LIDAR_GATE)
        self.fc = nn.Linear(LIDAR_GATE.out_dim, len(WINDOW_R))

    def forward(self, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.fc(self.extractor(lidar))
        return logits, window_gate_value(logits)

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        """On the raw batch, named like MMEN's aux outputs (what stage 1.2 learns and is tested on)."""
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        logits, g_l = self(lidar)
        return {"gate_logits": logits, "g_l": g_l, "nonfinite": nonfinite}


@register_network("main_gate", stage="s22", multimodal=True, gate=True)
class MainGate(nn.Module):
    """G^M: three camera gate extractors, its own LiDAR gate extractor, one FC to 4 logits.

    Its LiDAR extractor is a separate instance from G^L's (docs/design.md section 4).
    """

    def __init__(self) -> None:
        super().__init__()
        self.cams = nn.ModuleList(Extractor(CAMERA_GATE) for _ in range(N_CAMS))
        self.lidar = Extractor(LIDAR_GATE)
        self.fc = nn.Linear((N_CAMS * CAMERA_GATE.out_dim) + LIDAR_GATE.out_dim, N_CAMS + 1)

    def forward(self, cams: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        """``cams``: the raw ``uint8 [B, 3, 3, H, W]`` batch; each camera extractor converts what it reads."""
        return self.fc(torch.cat([per_camera(self.cams, cams).flatten(1), self.lidar(lidar)], 1))

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        """On the raw batch, named like MMEN's aux outputs (what stage 2.2 learns and is tested on)."""
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        return {"gate_logits": self(cams, lidar), "nonfinite": nonfinite}
