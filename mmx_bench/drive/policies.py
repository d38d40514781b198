"""Who steers in a closed-loop episode (:func:`mmx_bench.drive.episodes.run_episodes`): a trained network,
or, for the tests and as the reference, the expert itself and a constant command. Each is a ``Policy``:
the masked raw batch and the expert's command at each truck's true state in, ``{"steer": [E]}`` out
(MMEN also ``{"route": [E]}``)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from mmx_bench.drive.episodes import Policy


def expert_policy(cams: torch.Tensor, lidar: torch.Tensor, expert: np.ndarray) -> dict[str, np.ndarray]:
    """The expert itself (its demand at the true state): the reference for what a policy could do."""
    return {"steer": expert}


def constant_policy(value: float) -> Policy:
    def policy(cams: torch.Tensor, lidar: torch.Tensor, expert: np.ndarray) -> dict[str, np.ndarray]:
        return {"steer": np.full(len(expert), value)}

    return policy


def network_policy(outputs: Callable[[torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]) -> Policy:
    """A trained network's outputs function (``runtime.output_fn``: eval mode, the profile's precision
    and layout, as the offline evaluation runs it): one batched forward per step; MMEN also reports its
    route. A module's ``forward_aux`` does as well (the tests)."""

    @torch.inference_mode()
    def policy(cams: torch.Tensor, lidar: torch.Tensor, expert: np.ndarray) -> dict[str, np.ndarray]:
        out = outputs(cams, lidar)
        res = {"steer": out["steer"].float().cpu().numpy()}
        if "route" in out:
            res["route"] = out["route"].cpu().numpy()
        return res

    return policy
