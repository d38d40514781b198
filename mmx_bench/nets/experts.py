"""The paper's gated experts: the stage networks (1.1, 1.3, 2.1) and MMEN itself.

Stage 1.1 (``s11``) learns which LiDAR window matters with five window experts and a soft
gate; 1.2 distils that gate into G^L; 1.3 (``lidar_gating``) crops with the frozen G^L.
Stage 2.1 (``s21``) learns which sensor matters with a soft gate over the four sensor
features; 2.2 distils it into the main gate G^M. Stage 3 (``mmen``) joins them and runs,
per sample, only the expert the main gate picks (equations 1-5 of the paper).
"""

from __future__ import annotations

import torch
from torch import nn

from mmx_bench.nets.base import FlopRow, Head, SteeringNet, pixels, read_inputs, register_network
from mmx_bench.nets.extractors import CAMERA_EXPERT, LIDAR_EXPERT, Extractor
from mmx_bench.nets.fusion import FEAT, N_SENSORS, NetGated, fused_dim, soft_gated_head
from mmx_bench.nets.gates import GateMLP, LidarGate, MainGate
from mmx_bench.sensors import CENTER_CAM, LIDAR_INDEX, N_CAMS, WINDOW, WINDOW_STARTS, crop_lidar


@register_network("s11", stage="s11")
class LidarWindowExperts(SteeringNet):
    """Stage 1.1: five LiDAR experts on overlapping 60-degree windows, soft gate, head.

    The experts' features, scaled by the gate, are summed into the head (the mixture of
    equation 4, docs/design.md section 4), so the experts compete for the head.
    """

    FUSION = "sum"

    def __init__(self) -> None:
        super().__init__()
        self.experts = nn.ModuleList(Extractor(LIDAR_EXPERT) for _ in WINDOW_STARTS)
        self.gate = GateMLP(len(WINDOW_STARTS) * FEAT, len(WINDOW_STARTS))
        self.head = Head(fused_dim(len(WINDOW_STARTS), self.FUSION))

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        f = torch.stack([ex(lidar[..., s : s + WINDOW]) for ex, s in zip(self.experts, WINDOW_STARTS, strict=True)], 1)
        return soft_gated_head(self.gate, self.head, f, self.FUSION) | {"nonfinite": nonfinite}


@register_network("s11_concat", stage="s11")
class LidarWindowExpertsConcat(LidarWindowExperts):
    """Ablation of step 1.1: the gated window features concatenated into the head (the earlier reading)."""

    FUSION = "concat"


@register_network("lidar_windows", stage="diagnosis")
class FixedLidarWindows(SteeringNet):
    """Diagnosis: a LiDAR expert + head on each of the five fixed 60-degree windows, side by side.

    The five pairs share no parameter and train on the sum of their MSEs, so with Adam each pair
    follows exactly the updates it would get trained alone on the same batches. ``steer`` is the
    mean of the five predictions; ``window_steer`` ``[B, 5]`` holds each window's.
    """

    def __init__(self) -> None:
        super().__init__()
        self.experts = nn.ModuleList(Extractor(LIDAR_EXPERT) for _ in WINDOW_STARTS)
        self.heads = nn.ModuleList(Head(LIDAR_EXPERT.out_dim) for _ in WINDOW_STARTS)

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        ws = torch.stack([h(ex(lidar[..., s : s + WINDOW]))
                          for ex, h, s in zip(self.experts, self.heads, WINDOW_STARTS, strict=True)], 1)
        return {"steer": ws.mean(1), "window_steer": ws, "nonfinite": nonfinite}


def lidar_branch(gate: LidarGate, expert: Extractor, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Equations 3-4: g_L = G^L(x4), crop x4 at g_L, v4 = [E4(x4'), g_L] (513 values)."""
    _, g_l = gate(lidar)
    v = expert(crop_lidar(lidar, g_l))
    return torch.cat([v, g_l[:, None]], 1), g_l


@register_network("lidar_gating", stage="s13", paper_row="LiDAR with gating (step 1.3)", paper_mflops=28.15)
class LidarGating(SteeringNet):
    """Stage 1.3, "LiDAR with gating": frozen G^L, crop, LiDAR expert, head on [v, g_L]."""

    def __init__(self) -> None:
        super().__init__()
        self.lidar_gate = LidarGate()
        self.lidar_expert = Extractor(LIDAR_EXPERT)
        self.head = Head(LIDAR_EXPERT.out_dim + 1)

    def forward_aux(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        feat, g_l = lidar_branch(self.lidar_gate, self.lidar_expert, lidar)
        return {"steer": self.head(feat), "g_l": g_l, "nonfinite": nonfinite}


@register_network("s21", stage="s21", multimodal=True)
class SensorExperts(NetGated):
    """Stage 2.1: three camera experts and LiDAR_full, soft gate over the four, head.

    NetGated's extractors and gate, but the gate-scaled features are summed into the head
    (the mixture of equation 4), and it trains on one failure case per network with the
    sparsity loss, so that its gate learns which sensor matters.
    """

    FUSION = "sum"


@register_network("s21_concat", stage="s21", multimodal=True)
class SensorExpertsConcat(SensorExperts):
    """Ablation of step 2.1: the gated sensor features concatenated into the head, as NetGated does."""

    FUSION = "concat"


@register_network(
    "mmen",
    stage="s3",
    multimodal=True,
    rows=(
        FlopRow("mmen_lidar", "Ours, chosen sensor LiDAR", 35.71, route=LIDAR_INDEX),
        FlopRow("mmen_camera", "Ours, chosen sensor camera", 58.15, route=CENTER_CAM),
    ),
)
class MMEN(SteeringNet):
    """The multi-modal experts network ("Ours"): main gate, then only the chosen expert.

    The main gate runs on every sample; G^L and the LiDAR expert only on samples routed to
    LiDAR, a camera expert only on samples routed to that camera. The batch is grouped by
    route (gather, run each expert once on its sub-batch, scatter back), so there is no
    per-sample Python loop. The head sees [sum_i g^M_i v_i, g^M] (517 values), g^M one-hot.
    """

    def __init__(self) -> None:
        super().__init__()
        self.main_gate = MainGate()
        self.lidar_gate = LidarGate()
        self.lidar_expert = Extractor(LIDAR_EXPERT)
        self.cam_experts = nn.ModuleList(Extractor(CAMERA_EXPERT) for _ in range(N_CAMS))
        self.head = Head(FEAT + 1 + N_SENSORS)

    def forward_aux(
        self, cams: torch.Tensor, lidar: torch.Tensor, route: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """``route`` (``[B]`` sensor indices) overrides the main gate's choice (FLOP counting)."""
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        gate_logits = self.main_gate(cams, lidar)  # on the raw cams: each extractor converts what it reads
        if route is None:
            route = gate_logits.argmax(1)
        b = lidar.shape[0]
        # One host sync for the route sizes, then each selected expert runs once on its sub-batch.
        counts = torch.bincount(route, minlength=N_SENSORS).tolist()
        if max(counts) == b:
            # Every sample takes one route (always so at batch 1): no gather, no scatter.
            r = counts.index(b)
            v, g = self._branch(r, cams, lidar)
            g_l = g if g is not None else lidar.new_full((b,), float("nan"))
        else:
            # Gather by route (a stable sort keeps each sub-batch in input order), run, scatter back.
            order = torch.argsort(route, stable=True)
            parts, g_l = [], lidar.new_full((b,), float("nan"))  # NaN where G^L did not run
            for r, idx in enumerate(order.split(counts)):
                if idx.numel() == 0:
                    continue
                feat, g = self._branch(r, cams, lidar, idx)
                parts.append(feat)
                if g is not None:
                    g_l = g_l.index_copy(0, idx, g.to(g_l.dtype))
            feats = torch.cat(parts)  # under autocast the experts' dtype, not the input's
            v = feats.new_empty(b, FEAT + 1).index_copy_(0, order, feats)
        steer = self.route_head(v, route)
        return {"steer": steer, "route": route, "gate_logits": gate_logits, "g_l": g_l, "nonfinite": nonfinite}

    def forward_train(self, cams: torch.Tensor, lidar: torch.Tensor, generator: torch.Generator,
                      relaxation: str = "none") -> dict[str, torch.Tensor]:
        return self.forward_soft(cams, lidar) if relaxation == "soft" else self.forward_aux(cams, lidar)

    def forward_soft(self, cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        """The relaxation that trains the main gate jointly with the experts (ablation ``mmen_e2e``).

        Every expert runs on every sample and the head sees [sum_i g_i v_i, g] with g the main
        gate's softmax instead of its one-hot argmax; at g one-hot this is ``forward_aux``.
        The crop at g_L is an index, so G^L learns only through the g_L fed to the head.
        """
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        logits = self.main_gate(cams, lidar)
        v = torch.stack([self._branch(r, cams, lidar)[0] for r in range(N_SENSORS)], 1)  # [B, 4, 513]
        g = logits.softmax(-1).to(v.dtype)
        steer = self.head(torch.cat([(v * g[:, :, None]).sum(1), g], 1))
        return {"steer": steer, "gate": g.float(), "gate_logits": logits, "nonfinite": nonfinite}

    def _branch(
        self, r: int, cams: torch.Tensor, lidar: torch.Tensor, idx: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Sensor ``r``'s 513-value feature v_r on samples ``idx`` (all if None), and g_L for LiDAR.

        Only the input that sensor's expert reads is gathered (one camera, or the LiDAR scan).
        """
        def pick(x: torch.Tensor) -> torch.Tensor:
            return x if idx is None else x.index_select(0, idx)

        if r == LIDAR_INDEX:
            return self.lidar_feature(pick(lidar))
        return self.camera_feature(r, pick(cams[:, r])), None

    def lidar_feature(self, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """v_4 = [E4(x4 cropped at g_L), g_L] and g_L, from the (finite) scan."""
        return lidar_branch(self.lidar_gate, self.lidar_expert, lidar)

    def camera_feature(self, r: int, cam: torch.Tensor) -> torch.Tensor:
        """v_r = [E_r(camera r), 0] from that camera's raw ``uint8 [B, 3, H, W]`` image."""
        e = self.cam_experts[r](pixels(cam))
        return torch.cat([e, e.new_zeros(e.shape[0], 1)], 1)

    def route_head(self, v: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        """The head on [v, one-hot(route)] (517 values): the steering of routed samples."""
        return self.head(torch.cat([v, nn.functional.one_hot(route, N_SENSORS).to(v.dtype)], 1))
