"""Where a stage's files live and the checkpoints it leaves: ``runs/<tag>/seed<S>/<STAGE>.pt``.

A finished stage's file holds the best weights on the val split, the dataset fingerprint and the
network's architecture id; later stages load their inits and teachers from it, refusing one made from
another dataset or another version of the network.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mmx_bench import tracking
from mmx_bench.config import Profile, StageConfig, default_data_dir, load_profile, load_stage, profile_tag, runs_root
from mmx_bench.data.format import Dataset, open_dataset
from mmx_bench.io import atomic_torch_save, atomic_write_text
from mmx_bench.nets import create_network, network_spec


class StageError(RuntimeError):
    """A stage cannot run as asked (missing or mismatched checkpoint, ...)."""


@dataclass(frozen=True)
class StagePaths:
    root: Path  # runs/<tag>/seed<S>

    def final(self, stage: str) -> Path:
        return self.root / f"{stage}.pt"

    def workdir(self, stage: str) -> Path:
        return self.root / stage

    def cache(self, name: str) -> Path:
        return self.root / "cache" / f"{name}.pt"

    def evaluation(self, kind: str, network: str) -> Path:
        """The file a finished evaluation of ``network`` (kind ``drive`` or ``robustness``) writes last."""
        return self.root / kind / f"{network}.json"


def stage_paths(tag: str, seed: int) -> StagePaths:
    return StagePaths(runs_root() / tag / f"seed{seed}")


def build_net(cfg: StageConfig) -> nn.Module:
    return create_network(cfg.network)


def arch_id(net: nn.Module) -> str:
    """A fingerprint of the architecture: module tree and parameter shapes."""
    desc = repr(net) + json.dumps([(k, list(v.shape)) for k, v in net.state_dict().items()])
    return hashlib.sha256(desc.encode()).hexdigest()[:16]


def save_final(path: Path, net: nn.Module, meta: dict) -> None:
    atomic_torch_save(path, {"state_dict": net.state_dict(), "meta": meta})


def final_meta(path: Path) -> dict:
    """A finished stage's file's ``meta`` (its run id, metrics, dataset ...), the weights not read."""
    return torch.load(path, map_location="cpu", weights_only=True, mmap=True)["meta"]


def load_final(path: Path, fingerprint: str, net: nn.Module | None = None) -> dict:
    """Load a finished stage's file, refusing one from another dataset or network version."""
    if not path.is_file():
        raise StageError(f"{path}: missing; run its stage first (make runs it as a dependency)")
    ck = torch.load(path, map_location="cpu", weights_only=True)
    meta = ck["meta"]
    if meta["dataset"] != fingerprint:
        raise StageError(f"{path}: made from dataset {meta['dataset']}, this run uses {fingerprint}; "
                         "delete it (or the runs/ folder) to retrain")
    if net is not None and meta["arch"] != arch_id(net):
        raise StageError(f"{path}: made by another version of network {meta['network']!r} "
                         f"(arch {meta['arch']}, now {arch_id(net)}); delete it to retrain")
    return ck


def already_finished(final: Path, stage: str, seed: int, fingerprint: str, net: nn.Module | None = None) -> bool:
    """Whether a stage's finished file exists (and says so); a stale one (another dataset or network version) is
    refused instead of silently kept."""
    if not final.is_file():
        return False
    load_final(final, fingerprint, net)
    print(f"[{stage} seed {seed}] already finished: {final}")
    return True


def stage_meta(stage: str, network: str, fingerprint: str, net: nn.Module, seed: int, tag: str, run_id: str,
               metrics: dict[str, float]) -> dict:
    """What a finished stage's file records beside its weights (read back by :func:`final_meta`)."""
    return {"stage": stage, "network": network, "dataset": fingerprint, "arch": arch_id(net), "seed": seed,
            "profile": tag, "run_id": run_id, "metrics": metrics}


def load_stage_net(stage: str, paths: StagePaths, fingerprint: str) -> nn.Module:
    """A finished stage's network with its checkpoint's weights (refusing a stale or missing file)."""
    net = build_net(load_stage(stage))
    net.load_state_dict(load_final(paths.final(stage), fingerprint, net)["state_dict"])
    return net


def init_from(net: nn.Module, cfg: StageConfig, paths: StagePaths, fingerprint: str) -> None:
    """Copy the modules ``cfg.init`` names from earlier stages' checkpoints."""
    for prefix, src in cfg.init.items():
        stage, _, sub = src.partition(":")
        src_cfg = load_stage(stage)
        ck = load_final(paths.final(stage), fingerprint, build_net(src_cfg))
        sd = {k.removeprefix(f"{sub}.") if sub else k: v for k, v in ck["state_dict"].items()
              if not sub or k.startswith(f"{sub}.")}
        target = net.get_submodule(prefix) if prefix else net
        target.load_state_dict(sd, strict=True)


@dataclass(frozen=True)
class Trained:
    """One seed's trained network with what an evaluation of it (``make drive``, ``make robustness``) records."""

    network: str
    seed: int
    net: nn.Module
    profile: Profile
    dataset: Dataset
    tag: str  # profile_tag: the profile, or the profile on another data folder
    paths: StagePaths

    def run_tags(self, kind: str) -> dict[str, str]:
        """The MLflow tags of the evaluation's runs (``mmx.kind`` = ``kind``)."""
        return tracking.run_tags(kind, network_spec(self.network).stage, self.network, self.tag, self.seed,
                                 self.dataset.fingerprint)

    def finish(self, kind: str, record: dict) -> Path:
        """Write the evaluation's target file, last (make's mark that it finished), and return its path."""
        out = self.paths.evaluation(kind, self.network)
        atomic_write_text(out, json.dumps(record | {"dataset": self.dataset.fingerprint}, indent=1) + "\n")
        return out


def load_trained(network: str, profile: str, seed: int, data: Path | None,
                 check_data: Callable[[Dataset], object] | None = None) -> Trained:
    """The final network of ``network``'s stage for ``seed``; the tracking store is checked first, and a
    missing or stale checkpoint refused, before any long work. ``check_data`` refuses a dataset the
    evaluation cannot use (it raises) before the checkpoint is looked for, so that refusal names the real cause."""
    prof = load_profile(profile)
    ds = open_dataset(data or default_data_dir(profile))
    if check_data is not None:
        check_data(ds)
    tracking.check_tracking_uri()
    tag = profile_tag(profile, data)
    paths = stage_paths(tag, seed)
    net = load_stage_net(network_spec(network).stage_file, paths, ds.fingerprint)
    return Trained(network, seed, net, prof, ds, tag, paths)
