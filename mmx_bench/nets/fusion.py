"""Fusion networks of Table II: the concatenation Baseline, NetGated and Sensor Dropout.

All three run every extractor on every sample (3 camera experts + LiDAR_full), which is
what MMEN's conditional execution is compared against.
"""

from __future__ import annotations

import torch
from torch import nn

from mmx_bench.nets.base import Head, SteeringNet, per_camera, read_inputs, register_network
from mmx_bench.nets.extractors import CAMERA_EXPERT, LIDAR_FULL, Extractor
from mmx_bench.nets.gates import GateMLP
from mmx_bench.sensors import N_CAMS

N_SENSORS = N_CAMS + 1
FEAT = CAMERA_EXPERT.out_dim  # 512, the same for LIDAR_FULL


def gated_fusion(f: torch.Tensor, g: torch.Tensor, how: str) -> torch.Tensor:
    """Features ``f [B, k, D]`` weighted by the gate ``g [B, k]``: summed (``"sum"``, the mixture of
    equation 4: ``[B, D]``) or concatenated (``"concat"``, NetGated's form: ``[B, k D]``)."""
    weighted = f * g[:, :, None].to(f.dtype)
    if how == "sum":
        return weighted.sum(1)
    if how == "concat":
        return weighted.flatten(1)
    raise ValueError(f"fusion {how!r}: expected 'sum' or 'concat'")


def soft_gated_head(gate: GateMLP, head: Head, f: torch.Tensor, how: str) -> dict[str, torch.Tensor]:
    """A soft gate over ``k`` features ``f [B, k, D]`` (softmax of ``gate`` on their concatenation), the
    features fused by it as ``how``, and ``head`` on the result: NetGated's forward and the soft stages'."""
    logits = gate(f.flatten(1))
    g = logits.softmax(-1)
    return {"steer": head(gated_fusion(f, g, how)), "gate": g, "gate_logits": logits}


def fused_dim(k: int, how: str) -> int:
    """Width of :func:`gated_fusion`'s output for ``k`` features of ``FEAT`` values."""
    return k * FEAT if how == "concat" else FEAT


class FourSensorFeatures(nn.Module):
    """The four 512-d sensor features, ``[B, 4, 512]`` in the gates' order (left, center, right, LiDAR)."""

    def __init__(self) -> None:
        super().__init__()
        self.cam_experts = nn.ModuleList(Extractor(CAMERA_EXPERT) for _ in range(N_CAMS))
        self.lidar_expert = Extractor(LIDAR_FULL)

    def forward(self, cams: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        return torch.cat([per_camera(self.cam_experts, cams), self.lidar_expert(lidar.float())[:, None]], 1)


@register_network("baseline", multimodal=True, paper_row="Baseline (BL)", paper_mflops=204.69)
class Baseline(SteeringNet):
    """Concatenate the four sensor features, FC head; trained end to end."""

    def __init__(self) -> None:
        super().__init__()
        self.features = FourSensorFeatures()
        self.head = Head(N_SENSORS * FEAT)

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        return {"steer": self.head(self.features(cams, lidar).flatten(1)), "nonfinite": nonfinite}


@register_network("netgated", multimodal=True, paper_row="NetGated (NG)", paper_mflops=204.90)
class NetGated(SteeringNet):
    """Patel et al. 2017: a gate MLP (2048 -> 64 -> 4, softmax) weights the four embeddings.

    The weighted embeddings are concatenated into the head (docs/design.md section 4); subclasses
    that fuse as a mixture set ``FUSION = "sum"``.
    """

    FUSION = "concat"

    def __init__(self) -> None:
        super().__init__()
        self.features = FourSensorFeatures()
        self.gate = GateMLP(N_SENSORS * FEAT, N_SENSORS)
        self.head = Head(fused_dim(N_SENSORS, self.FUSION))

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        return soft_gated_head(self.gate, self.head, self.features(cams, lidar), self.FUSION) | {"nonfinite": nonfinite}


@register_network("sensor_dropout", multimodal=True, paper_row="Sensor Dropout (SD)", paper_mflops=204.69)
class SensorDropout(SteeringNet):
    """Liu et al. 2017: the Baseline's architecture, trained with random sensor-subset dropout.

    ``keep`` (``[B, 4]``, 0/1, training only) zeroes the dropped feature blocks and rescales the
    kept ones by total / kept dimension. At test time ``keep`` is None: the network sees the
    same zeroed raw inputs as every other network, with no mask and no oracle.
    """

    def __init__(self) -> None:
        super().__init__()
        self.features = FourSensorFeatures()
        self.head = Head(N_SENSORS * FEAT)

    def forward_aux(
        self, cams: torch.Tensor, lidar: torch.Tensor, keep: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        f = self.features(cams, lidar)
        out = {"steer_full": self.head(f.flatten(1)), "nonfinite": nonfinite}
        if keep is None:
            out["steer"] = out["steer_full"]
        else:
            keep = keep.to(f.dtype)
            scale = N_SENSORS / keep.sum(1, keepdim=True)  # equal block sizes: total dim / kept dim
            out["steer"] = self.head((f * (keep * scale)[:, :, None]).flatten(1))
        return out

    def forward_train(self, cams: torch.Tensor, lidar: torch.Tensor, generator: torch.Generator,
                      relaxation: str = "none") -> dict[str, torch.Tensor]:
        """A random non-empty sensor subset per sample is kept (``steer``), beside the full output."""
        keep = sample_sensor_subsets(cams.shape[0], generator).to(lidar.device)
        return self.forward_aux(cams, lidar, keep=keep)


def sample_sensor_subsets(batch: int, generator: torch.Generator) -> torch.Tensor:
    """One of the 2^4 - 1 non-empty sensor subsets per sample, uniformly, as ``[B, 4]`` 0/1."""
    code = torch.randint(1, 2**N_SENSORS, (batch,), generator=generator)
    return ((code[:, None] >> torch.arange(N_SENSORS)) & 1).float()
