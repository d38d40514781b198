"""Beyond the paper: MMEN with its main gate's two largest choices (``mmen_top2``).

The paper calls the extension to the top-k experts straightforward and does not build it.
Here the main gate's two largest logits are renormalised (a softmax over the two), both
chosen experts run on the sample, and the head sees [w1 v_r1 + w2 v_r2, w], ``w`` the four
gate weights with zeros off the two choices: the soft mixture of ``MMEN.forward_soft``
restricted to two experts. It trains as stage 3 does (stage file ``s3_top2``: the same
parts, both gates frozen), so it costs one expert more than MMEN per sample and differs
from it only in the choice rule.
"""

from __future__ import annotations

import torch

from mmx_bench.nets.base import FlopRow, read_inputs, register_network
from mmx_bench.nets.experts import MMEN
from mmx_bench.nets.fusion import FEAT, N_SENSORS
from mmx_bench.sensors import CENTER_CAM, LIDAR_INDEX

TOP_K = 2


@register_network(
    "mmen_top2",
    stage="s3_top2",
    multimodal=True,
    rows=(
        FlopRow("mmen_top2_lidar_camera", "Ours top-2 (beyond the paper), LiDAR and a camera", None,
                route=(LIDAR_INDEX, 1)),
        FlopRow("mmen_top2_cameras", "Ours top-2 (beyond the paper), two cameras", None, route=(0, CENTER_CAM)),
    ),
)
class MMENTop2(MMEN):
    """MMEN routed to its main gate's two largest choices, renormalised; both experts run (beyond the paper)."""

    def forward_aux(
        self, cams: torch.Tensor, lidar: torch.Tensor, route: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """``route`` (``[B, 2]`` distinct sensor indices) overrides the two choices (FLOP counting).

        ``route`` in the output is the first choice (as MMEN's, for Table I's gate accuracy),
        ``route2`` the second; ``gate`` the two weights in place, zero elsewhere.
        """
        cams, lidar, nonfinite = read_inputs(cams, lidar)
        gate_logits = self.main_gate(cams, lidar)  # on the raw cams: each extractor converts what it reads
        if route is None:
            route = gate_logits.topk(TOP_K, 1).indices  # [B, 2], the larger first
        w = gate_logits.gather(1, route).float().softmax(1)  # renormalised over the two
        gate = torch.zeros_like(gate_logits, dtype=w.dtype).scatter(1, route, w)  # [B, 4]
        b = lidar.shape[0]
        v = lidar.new_zeros(b, FEAT + 1)  # accumulated in fp32: under autocast the routes' dtypes differ
        g_l = lidar.new_full((b,), float("nan"))  # NaN where G^L did not run
        for r in range(N_SENSORS):
            # Each expert runs once, on the samples that chose it first or second.
            idx = (route == r).any(1).nonzero().squeeze(1)
            if idx.numel() == 0:
                continue
            feat, g = self._branch(r, cams, lidar, None if idx.numel() == b else idx)
            v = v.index_add(0, idx, feat.float() * gate[idx, r, None])
            if g is not None:
                g_l = g_l.index_copy(0, idx, g.to(g_l.dtype))
        steer = self.head(torch.cat([v, gate], 1))
        return {"steer": steer, "route": route[:, 0], "route2": route[:, 1], "gate": gate,
                "gate_logits": gate_logits, "g_l": g_l, "nonfinite": nonfinite}
