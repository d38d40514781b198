"""Drive one trained network of one seed through every episode and record it in MLflow.

``mmx-bench drive-net NETWORK --profile P --seed S`` (a make file target per network and seed):
loads the network's final checkpoint, drives the test maps' episodes (every failure schedule),
logs two runs with ``mmx.kind = drive``, one per schedule family (``whole``: cases 0-5 each for a
whole episode, metrics ``<measure>_case<c>``; ``mixed``: metrics ``<measure>_mixed`` and, over the
steps when case c held, ``<measure>_mixed_case<c>``), with the step logs as ``episodes_<family>.npz`` and, for
the mixed family, an animation of the first mixed episode. The target file is written last.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mmx_bench import tracking
from mmx_bench.config import DataConfig, DriveConfig, from_dict
from mmx_bench.data.format import Dataset, DatasetError
from mmx_bench.drive.animation import write_gif
from mmx_bench.drive.episodes import DriveMap, EpisodeLog, plan_episodes, run_episodes
from mmx_bench.drive.metrics import summarise
from mmx_bench.drive.policies import network_policy
from mmx_bench.drive.schedules import WHOLE
from mmx_bench.io import short_digest
from mmx_bench.nets import list_networks, network_spec
from mmx_bench.sim.generate import SIM_VERSION, split_maps
from mmx_bench.sim.truck import HZ


def drive_networks() -> list[str]:
    """The networks that drive: every network with a row in Table III (references, BL, NG, SD, LiDAR with
    gating, MMEN and the top-2 extension), from the registry."""
    return [n for n in list_networks() if network_spec(n).rows]


def simulated_config(ds: Dataset) -> DataConfig:
    """The simulator settings that made ``ds``, so the drive uses the very maps of its test split."""
    src = ds.manifest.get("source") or {}
    if src.get("generator") != "mmx_bench.sim":
        raise DatasetError(f"{ds.path}: closed-loop driving needs a simulated dataset (manifest source "
                           f"generator {src.get('generator')!r}, expected 'mmx_bench.sim'): an imported "
                           "recording has no world to drive in")
    if src.get("sim_version") != SIM_VERSION:
        raise DatasetError(f"{ds.path}: made by simulator version {src.get('sim_version')}, this code is version "
                           f"{SIM_VERSION}; simulate it again (make data)")
    cfg = from_dict(DataConfig, src["config"], f"{ds.path}/manifest.json source.config")
    assert isinstance(cfg, DataConfig)
    return cfg


def drive_digest(cfg: DriveConfig) -> str:
    return short_digest(dataclasses.asdict(cfg))


def family_metrics(logs: list[EpisodeLog], family: str, takeover_s: float) -> dict[str, float]:
    """MLflow metrics of one schedule family (see the module docstring for the names)."""
    out: dict[str, float] = {}
    if family == "whole":
        for name in WHOLE:
            part = [g for g in logs if g.episode.schedule.name == name]
            out |= {f"{k}_{name}": v for k, v in summarise(part, takeover_s).items()}
        return out
    part = [g for g in logs if g.episode.schedule.name == "mixed"]
    for k, v in summarise(part, takeover_s).items():
        measure, sep, case = k.rpartition("_case")
        out[f"{measure}_mixed_case{case}" if sep else f"{k}_mixed"] = v
    return out


def save_logs(path: Path, logs: list[EpisodeLog]) -> Path:
    """Every step of ``logs`` in one npz: per-step columns plus the episode each step belongs to."""
    fields = ("pose", "after", "command", "executed", "expert", "route", "case", "autonomous", "intervention",
              "collision", "offset", "speed")
    arrays = {f: np.concatenate([getattr(g, f) for g in logs]) for f in fields}
    arrays["episode"] = np.concatenate([np.full(len(g.speed), i) for i, g in enumerate(logs)])
    arrays["map_index"] = np.array([g.episode.map_index for g in logs])
    arrays["schedule"] = np.array([g.episode.schedule.name for g in logs])
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def drive_network(network: str, profile: str, seed: int, data: Path | None = None) -> Path:
    from mmx_bench.train import checkpoints, runtime

    if network not in drive_networks():
        raise ValueError(f"network {network!r} does not drive: expected one of {drive_networks()}")
    trained = checkpoints.load_trained(network, profile, seed, data, check_data=simulated_config)
    ds, prof, net = trained.dataset, trained.profile, trained.net
    cfg = prof.drive
    sim = simulated_config(ds)
    maps = [DriveMap(w, pace) for w, pace in split_maps(sim, "test")]
    episodes = plan_episodes(maps, cfg)
    first_mixed = next(i for i, e in enumerate(episodes) if e.schedule.name == "mixed")
    n_steps = round(cfg.duration_s * HZ)
    print(f"[drive] {network} seed {seed}: {len(episodes)} episodes on {len(maps)} test maps, up to {n_steps} "
          "steps each", flush=True)
    bar = tqdm(total=n_steps, unit="step", desc=f"drive {network} seed{seed}", file=sys.stderr, leave=False)
    t0 = time.perf_counter()
    policy = network_policy(runtime.output_fn(net, runtime.Runtime.of(prof)))
    logs, frames = run_episodes(policy, maps, episodes, cfg, sim.sim, render_seed=seed,
                                on_step=lambda t, n: bar.update(1), keep_frames=first_mixed)
    wall = time.perf_counter() - t0
    bar.close()
    frames_driven = sum(len(g.speed) for g in logs)
    tags = trained.run_tags("drive") | {"mmx.drive": drive_digest(cfg)}
    params = {f"drive.{k}": v for k, v in dataclasses.asdict(cfg).items()}
    run_ids, summary = {}, {}  # per family: the MLflow run, its metrics
    with tempfile.TemporaryDirectory() as tmp:
        for family in ("whole", "mixed"):
            part = [g for g in logs if (g.episode.schedule.name == "mixed") == (family == "mixed")]
            summary[family] = family_metrics(part, family, cfg.takeover_s)
            metrics = summary[family] | {"wall_time_s": wall, "steps_per_s": frames_driven / wall}
            artifacts = [save_logs(Path(tmp) / f"episodes_{family}.npz", part)]
            if family == "mixed":
                artifacts.append(write_gif(Path(tmp) / f"drive_{network}.gif", frames, logs[first_mixed], network))
            run_ids[family] = tracking.log_finished_run(
                tracking.experiment_name(profile), f"drive {network} {family} seed{seed}",
                tags | {"mmx.schedule": family}, params, metrics, tuple(artifacts),
                dataset=ds)
    print(f"[drive] {network} seed {seed}: autonomy (mixed) {summary['mixed']['autonomy_mean_mixed']:.3f}, "
          f"{frames_driven} frames in {wall:.0f} s ({frames_driven / wall:.0f} steps/s)", flush=True)
    return trained.finish("drive", {"runs": run_ids, "drive": drive_digest(cfg)})
