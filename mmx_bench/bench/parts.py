"""Where MMEN's batch-1 time goes: each part of its routes timed alone, under a PyTorch variant and on ONNX
Runtime (``bench.md``'s parts table)."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache, partial

import numpy as np
import torch

from mmx_bench.bench.inputs import random_batch
from mmx_bench.bench.runners import OnnxRunners
from mmx_bench.bench.timing import Timing
from mmx_bench.nets import create_network
from mmx_bench.nets.base import camera_input
from mmx_bench.nets.inference import InferenceOptions, optimize_for_inference
from mmx_bench.sensors import CENTER_CAM, LIDAR_INDEX


def mmen_parts(net: torch.nn.Module) -> dict[str, tuple[Callable[..., object], tuple[torch.Tensor, ...]]]:
    """MMEN's parts at batch 1, each as (callable, inputs): what each route is made of."""
    from mmx_bench.nets.experts import lidar_branch
    from mmx_bench.sensors import crop_lidar

    cams, lidar = random_batch(1)
    g_l = torch.zeros(1)
    return {
        "main gate (every sample)": (net.main_gate, (cams, lidar)),
        "G^L": (net.lidar_gate, (lidar,)),
        "crop at g_L": (crop_lidar, (lidar, g_l)),
        "LiDAR expert (on the crop)": (net.lidar_expert, (crop_lidar(lidar, g_l),)),
        "G^L + crop + LiDAR expert": (partial(lidar_branch, net.lidar_gate, net.lidar_expert), (lidar,)),
        "camera expert (center)": (net.cam_experts[CENTER_CAM],
                                   (camera_input(cams, CENTER_CAM),)),
        "head": (net.head, (torch.zeros(1, net.head.net[0].in_features),)),
    }


@cache
def part_mflops() -> dict[str, float]:
    """Each part's MFLOPs (paper convention), counted with fvcore on the eager network."""
    from mmx_bench.flops import count_flops

    out = {}
    for name, (fn, args) in mmen_parts(create_network("mmen").eval()).items():
        out[name] = count_flops(fn, args).paper / 1e6 if isinstance(fn, torch.nn.Module) else math.nan
    return out


def mmen_part_timings(variant: str, opts: InferenceOptions | None) -> list[Timing]:
    """MMEN's parts at batch 1 under one variant: where the time of each route goes.

    The main gate runs on every sample whatever the route, so its time is a floor under both
    routes' latency; the LiDAR route adds G^L, the crop and the LiDAR expert, the camera route
    one camera expert.
    """
    if opts is None:
        raise ValueError(f"bench parts: {variant!r} is not a rewrite variant")
    net = optimize_for_inference(create_network("mmen"), opts)
    mflops = part_mflops()
    return [Timing(name, "-", 1, variant, "s3", partial(fn, *args), mflops.get(name, math.nan))
            for name, (fn, args) in mmen_parts(net).items()]


def onnx_part_timings(runners: OnnxRunners) -> list[Timing]:
    """MMEN's exported parts at batch 1 on ONNX Runtime, named as :func:`mmen_parts` names them (each route's
    graph includes the head, a 517 -> 64 -> 1 MLP)."""
    mmen = runners.trained
    cams, lidar = (t.numpy() for t in random_batch(1))
    cam = np.ascontiguousarray(cams[:, CENTER_CAM])
    mflops = part_mflops()
    fns = {"main gate (every sample)": partial(mmen.gate.run, None, {"cams": cams, "lidar": lidar}),
           "G^L + crop + LiDAR expert": partial(mmen.routes[LIDAR_INDEX].run, None, {"lidar": lidar}),
           "camera expert (center)": partial(mmen.routes[CENTER_CAM].run, None, {"cam": cam})}
    return [Timing(name, "-", 1, "onnxruntime", "s3", fn, mflops.get(name, math.nan)) for name, fn in fns.items()]
