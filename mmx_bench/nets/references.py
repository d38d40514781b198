"""Single-modality references of Table III: LiDAR only, Single Camera, Three Cameras."""

from __future__ import annotations

import torch
from torch import nn

from mmx_bench.nets.base import Head, SteeringNet, camera_input, per_camera, read_inputs, register_network
from mmx_bench.nets.extractors import CAMERA_EXPERT, LIDAR_FULL, Extractor
from mmx_bench.sensors import CENTER_CAM, N_CAMS


@register_network("lidar_only", paper_row="LiDAR only", paper_mflops=52.23)
class LidarOnly(SteeringNet):
    """LiDAR_full expert on the whole 180-degree scan, then the head."""

    def __init__(self) -> None:
        super().__init__()
        self.lidar_expert = Extractor(LIDAR_FULL)
        self.head = Head(LIDAR_FULL.out_dim)

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        return {"steer": self.head(self.lidar_expert(lidar)), "nonfinite": nonfinite}


@register_network("single_camera", paper_row="Single Camera", paper_mflops=50.58)
class SingleCamera(SteeringNet):
    """One camera expert on the center camera, then the head."""

    def __init__(self) -> None:
        super().__init__()
        self.cam_expert = Extractor(CAMERA_EXPERT)
        self.head = Head(CAMERA_EXPERT.out_dim)

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        return {"steer": self.head(self.cam_expert(camera_input(cams, CENTER_CAM))), "nonfinite": nonfinite}


@register_network("three_cameras", paper_row="Three Cameras", paper_mflops=151.48)
class ThreeCameras(SteeringNet):
    """A camera expert per camera, features concatenated into the head."""

    def __init__(self) -> None:
        super().__init__()
        self.cam_experts = nn.ModuleList(Extractor(CAMERA_EXPERT) for _ in range(N_CAMS))
        self.head = Head(N_CAMS * CAMERA_EXPERT.out_dim)

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        return {"steer": self.head(per_camera(self.cam_experts, cams).flatten(1)), "nonfinite": nonfinite}
