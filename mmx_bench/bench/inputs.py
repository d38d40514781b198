"""The benchmark's inputs: random batches of the right shapes, and MMEN's mixed batch (a real test batch
routed by the trained gate, or the paper's mix of routes forced)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mmx_bench.config import data_root
from mmx_bench.nets import create_network
from mmx_bench.sensors import CAMS_SHAPE, LIDAR_INDEX, LIDAR_SHAPE, N_CAMS, SENSOR_NAMES


def random_batch(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw inputs of the right shapes; the reference networks' cost does not depend on values."""
    g = torch.Generator().manual_seed(seed)
    cams = torch.randint(0, 256, (batch, *CAMS_SHAPE), dtype=torch.uint8, generator=g)
    return cams, torch.rand(batch, *LIDAR_SHAPE, generator=g)


def paper_route_mix(batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The failure case of sample i is 1 + i % 5 and its route the paper's choice for that case.

    The paper (Sec. IV, Fig. 7): with LiDAR enabled (cases 1, 3, 4, 5) the gate picks LiDAR;
    with LiDAR off (case 2) a camera, here the three in turn.
    """
    i = torch.arange(batch)
    case = 1 + i % 5
    route = torch.where(case == 2, (i // 5) % N_CAMS, torch.full_like(i, LIDAR_INDEX))
    return case, route


@dataclass
class MixedBatch:
    cams: torch.Tensor
    lidar: torch.Tensor
    route: torch.Tensor | None  # None: the trained main gate decides; else forced
    source: str  # one line for the tables


def mixed_batch(batch: int, profile: str | None) -> tuple[MixedBatch, torch.nn.Module]:
    """A real test batch under failure cases 1-5 and the trained MMEN, else a forced mix.

    With a trained ``runs/<profile>/seed0/s3.pt`` and its dataset, the first ``batch`` test
    samples get case 1 + i % 5 (case 1's camera as at evaluation) and the trained main gate
    routes them. If no checkpoint exists, or its gate sends the whole batch one way (so the
    batch is not mixed), the routes are forced to :func:`paper_route_mix`.
    """
    from mmx_bench.data.format import open_dataset
    from mmx_bench.sensors import apply_failure, eval_camera_choice
    from mmx_bench.train.checkpoints import StageError, load_stage_net, stage_paths

    net = create_network("mmen").eval()
    case, forced = paper_route_mix(batch)
    for prof in [profile] if profile else ["paper", "cpu", "tiny"]:
        paths, data = stage_paths(prof, 0), data_root() / prof
        if not (paths.final("s3").is_file() and (data / "manifest.json").is_file()):
            continue
        ds = open_dataset(data)
        try:  # the same refusal of a stale file (another dataset or network version) as every stage's
            net = load_stage_net("s3", paths, ds.fingerprint).eval()
        except StageError as e:
            print(f"bench: not using {prof}'s trained MMEN: {e}", flush=True)
            continue
        test = ds.split("test")
        n = min(batch, len(test))
        idx = torch.arange(batch) % n  # a test split smaller than the batch is repeated
        cams = torch.from_numpy(test.cams[:n].copy())[idx]
        lidar = torch.from_numpy(test.lidar[:n].astype("float32"))[idx]
        cams, lidar = apply_failure(cams, lidar, case, eval_camera_choice(ds.fingerprint, "test", idx))
        with torch.inference_mode():
            route = net.forward_aux(cams, lidar)["route"]
        if route.unique().numel() > 1:
            return MixedBatch(cams, lidar, None, f"trained MMEN ({prof}/seed0/s3.pt) on {batch} test samples, "
                                                 f"cases 1-5 in turn: {_mix_text(route)}"), net
        return MixedBatch(cams, lidar, forced, f"{prof}/seed0/s3.pt routes every test sample to "
                                               f"{SENSOR_NAMES[int(route[0])]}; routes forced to the paper's mix "
                                               f"on its test inputs: {_mix_text(forced)}"), net
    cams, lidar = random_batch(batch, seed=1)
    return MixedBatch(cams, lidar, forced, f"no trained MMEN: random inputs, routes forced to the paper's mix: "
                                           f"{_mix_text(forced)}"), net


def _mix_text(route: torch.Tensor) -> str:
    counts = torch.bincount(route, minlength=len(SENSOR_NAMES)).tolist()
    return ", ".join(f"{SENSOR_NAMES[i]} {100 * c / len(route):.0f}%" for i, c in enumerate(counts))


def route_fractions(route: torch.Tensor) -> tuple[float, float]:
    """(LiDAR, camera) fractions of a batch's routes."""
    lidar = float((route == LIDAR_INDEX).double().mean())
    return lidar, 1.0 - lidar


def gate_routes(net: torch.nn.Module, mixed: MixedBatch) -> torch.Tensor:
    with torch.inference_mode():
        return net.forward_aux(mixed.cams, mixed.lidar)["route"]
