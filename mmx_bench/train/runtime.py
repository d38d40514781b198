"""How a stage runs: device, precision (bf16 only where the CPU has it natively), memory layout,
threads, and a quiet Lightning; and the networks' outputs function in that runtime."""

from __future__ import annotations

import copy
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mmx_bench.config import Profile, StageConfig


@dataclass(frozen=True)
class Runtime:
    """How a stage trains and evaluates: the device, its precision (resolved once) and memory format."""

    device: str = "cpu"
    precision: str = "32-true"  # a Lightning precision, after the bf16 fallback
    channels_last: bool = False

    @property
    def bf16(self) -> bool:
        return self.precision.startswith("bf16")

    @classmethod
    def of(cls, profile: Profile, cfg: StageConfig | None = None) -> Runtime:
        """The profile's settings, where the stage (a precision check) sets none of its own."""
        t = profile.train
        own_precision = cfg.precision if cfg is not None else None
        own_layout = cfg.channels_last if cfg is not None else None
        device = "cuda" if t.accelerator in ("gpu", "cuda", "auto") and torch.cuda.is_available() else "cpu"
        return cls(device, resolve_precision(own_precision or t.precision, t.accelerator),
                   t.channels_last if own_layout is None else own_layout)


def channels_last_inputs(cams: torch.Tensor, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The raw batch laid out so that every camera view and the LiDAR scan are NHWC in memory.

    Same values, same shapes; convolutions then run in channels_last (oneDNN's preferred layout;
    ``make bench`` measures what it gains). ``cams[:, i]`` of the result is an NHWC view.
    """
    cams = cams.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    return cams, lidar.contiguous(memory_format=torch.channels_last)


OutputFn = Callable[[torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]  # (cams, lidar) -> named outputs


def output_fn(net: nn.Module, rt: Runtime = Runtime()) -> OutputFn:
    """The function ``fn(cams, lidar) -> outputs`` that the evaluation loop calls, in the profile's precision
    and layout.

    It runs a copy of ``net`` on the runtime's device and layout; ``net`` itself is left as it was.
    """
    net = copy.deepcopy(net).to(rt.device).eval()
    if rt.channels_last:
        net = net.to(memory_format=torch.channels_last)

    def fn(cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        if rt.channels_last:
            cams, lidar = channels_last_inputs(cams, lidar)
        with torch.autocast(rt.device, dtype=torch.bfloat16, enabled=rt.bf16):
            out = net.forward_aux(cams, lidar)
        return {k: v.float() if v.is_floating_point() else v for k, v in out.items()}

    return fn


def cpu_has_native_bf16() -> bool:
    """AVX-512 BF16 or AMX: bf16 runs natively (elsewhere oneDNN emulates it, slower than fp32)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


def resolve_precision(precision: str, accelerator: str) -> str:
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if precision.startswith("bf16") and on_cpu and not cpu_has_native_bf16():
        print(f"[precision] this CPU has no native bf16 (avx512_bf16 / amx_bf16): using 32-true, not {precision}")
        return "32-true"
    return precision


def trainer_kwargs(profile: Profile, rt: Runtime) -> dict:
    t = profile.train
    return {"accelerator": t.accelerator, "devices": t.devices, "num_nodes": t.num_nodes, "strategy": t.strategy,
            "precision": rt.precision}


def quiet_lightning() -> None:
    """Keep stage logs to what a user needs: Lightning's tips and third-party deprecations are noise here."""
    import logging
    import warnings

    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda",
                 "lightning.fabric.utilities.seed", "mlflow.store.db.utils", "alembic.runtime.migration"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for msg in (".*LeafSpec.*", ".*does not have many workers.*", ".*exists and is not empty.*",
                ".*smaller than the logging interval.*", ".*litlogger.*", ".*TPU available.*",
                ".*module\\(s\\) in eval mode.*", ".*but have no `val_dataloader`.*"):
        warnings.filterwarnings("ignore", message=msg)


def threads_from_env() -> None:
    n = os.environ.get("MMX_THREADS")
    if n:
        torch.set_num_threads(int(n))
