"""Profiles as dataclasses, loaded from ``experiments/profiles/<name>.yaml``.

A profile changes data volume, epochs and precision, never the architectures (seeds come from the
command line: the Makefile's SEEDS).
Loading is strict: an unknown key or a value of the wrong type is refused with a
one-line error naming the file and the key, before any work starts.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from mmx_bench.typed import ConfigError, from_dict

REPO_ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = REPO_ROOT / "experiments"
PROFILES_DIR = EXPERIMENTS / "profiles"


# Where generated things go; the Makefile exports the same variables (tests point them at tmp dirs).
def runs_root() -> Path:
    return Path(os.environ.get("MMX_RUNS_DIR") or REPO_ROOT / "runs")


def data_root() -> Path:
    return Path(os.environ.get("MMX_DATA_DIR") or REPO_ROOT / "data")


def profile_tag(profile: str, data_dir: Path | None) -> str:
    """``<profile>``, or ``<profile>-<folder>`` when training on a user's dataset (docs/design.md section 7)."""
    return profile if data_dir is None else f"{profile}-{Path(data_dir).resolve().name}"


def default_data_dir(profile: str) -> Path:
    """A profile's simulated dataset: ``data/<profile>``."""
    return data_root() / profile


def results_root() -> Path:
    return Path(os.environ.get("MMX_RESULTS_DIR") or REPO_ROOT / "results")


@dataclass
class SimConfig:
    """The simulated world's corridors and the expert driver's habits (``mmx_bench/sim/``).

    The defaults are the calibrated ones (docs/calibration.md); a probe of the calibration
    overrides them with ``mmx-bench data simulate --sim KEY=VALUE``.
    """

    look_ahead_scale: float = 1.5  # pure-pursuit look-ahead, times the speed-dependent 0.9-1.4 m
    swerve_every_s: float = 20.0  # mean time between recovery swerves; 0 = none
    offset_tolerance_m: float = 0.35  # offsets up to this are left alone (aim at the centre line shifted by them)
    # the share of that tolerance kept while an obstacle's offset lies within the look-ahead (0: aim at the gap
    # itself). 1 in round 5's data, where the expert passed obstacles within 0.3 m (docs/calibration.md)
    tolerance_near_obstacles: float = 1.0
    # a planning expert drives each of a few lines this far ahead (s) in its head and takes the first that keeps
    # 0.45 m from everything (sim/route.py); 0 = pure pursuit alone, as in round 5's data
    plan_horizon_s: float = 0.0
    lag_s: float = 0.3  # first-order reaction time of the hand
    saturate_above: float = 0.6  # a demand beyond this pushes the stick to its stop (a game pad's habit)
    steer_trim: float = 0.03  # the truck's steering pulls by this much (+ = right) when the stick is released
    camera_noise: float = 3.0  # the cameras' sensor noise, std in grey levels (a dim indoor scene is noisier)
    camera_blur_px: float = 0.0  # the cameras' defocus, Gaussian sigma in pixels (0 = sharp)
    # how far the floor's and the baseboards' colours stand from the wall paint, as the cameras see them
    # (1 = their own colours, 0 = the paint's); the LiDAR's reflectivity is the materials' own either way
    wall_floor_contrast: float = 0.1  # round 5 (docs/calibration.md): the cameras' main cue, muted as in a pale hallway
    width_lo: float = 1.35  # corridor widths (m); round 5 (docs/calibration.md): 1.2-2.2 m cost one window too much
    width_hi: float = 2.6
    leg_lo: float = 3.0  # corridor legs between turns (m)
    leg_hi: float = 7.0
    obstacle_min_leg_m: float = 5.5  # boxes and pillars stand only on legs longer than this
    obstacle_margin_m: float = 2.5  # ... and at least this far from the leg's ends
    obstacle_every_m: float = 6.0  # one obstacle per this many metres of such a leg, on average (Poisson)


@dataclass
class DataConfig:
    """What the simulator writes for this profile (frames per split)."""

    train: int = 400
    val: int = 120
    test: int = 120
    seed: int = 0  # the world's seed: same seed, byte-identical dataset
    maps_train: int = 4
    maps_val: int = 2
    maps_test: int = 2
    sim: SimConfig = field(default_factory=SimConfig)


@dataclass
class TrainConfig:
    """Trainer settings shared by every stage unless a stage file overrides them."""

    batch_size: int = 32
    epochs: int = 2
    samples_per_bin: int = 64  # K: examples drawn per steering bin and epoch
    precision: str = "32-true"
    channels_last: bool = False
    accelerator: str = "cpu"
    devices: int | str = 1
    num_nodes: int = 1
    strategy: str = "auto"
    num_workers: int = 0
    eval_batch_size: int = 128


@dataclass
class StageConfig:
    """One training stage (docs/design.md section 5). A stage file sets only what differs.

    ``init`` maps a module prefix of this stage's network to ``"stage:prefix"`` of an
    earlier stage's checkpoint (an empty prefix means the whole module); ``frozen`` lists
    module prefixes that stay frozen (no gradient, BatchNorm in eval mode); ``frozen_bn`` lists prefixes whose
    BatchNorm layers stay in eval mode (the running statistics of the stage they came from) while everything trains.
    """

    network: str = ""  # a registry id, or "lidar_gate" / "main_gate" for the distillation stages
    objective: str = "regress"  # regress | distill_lidar_gate | distill_main_gate | diagnose (evaluation only)
    diagnosis: str = ""  # objective diagnose: which one (mmx_bench/train/diagnosis.py)
    cases: list[int] = field(default_factory=lambda: [0])  # failure cases trained on, mixed per sample
    needs: list[str] = field(default_factory=list)  # stages whose checkpoints it needs (distillation: the teachers)
    init: dict[str, str] = field(default_factory=dict)
    frozen: list[str] = field(default_factory=list)
    frozen_bn: list[str] = field(default_factory=list)  # prefixes whose BatchNorm keeps its statistics; weights train
    lr: float = 1e-3
    lr_schedule: str = "constant"  # constant (the paper names no schedule) | cosine (decays to 0 over the stage)
    lr_warmup_epochs: float = 1.0  # linear warm-up of the lr over the first epochs (0 = none); before either schedule
    alpha: float = 0.0  # weight of the sparsity loss (gated stages)
    beta: float = 0.0  # weight of the negative-entropy loss (gated stages)
    kd_temperature: float = 1.0
    kd_weight: float = 0.9
    sd_lambda: float = 0.0  # Sensor Dropout's auxiliary loss weight
    epochs: int | None = None  # None: the profile's
    schedule_factor: int = 1  # train this many times the epochs (the sufficiency check of docs/design.md section 8)
    samples_per_bin: int | None = None  # None: the profile's
    precision: str | None = None  # None: the profile's (a precision ablation sets it)
    channels_last: bool | None = None  # None: the profile's
    per_case: bool = False  # one stage per failure case: <stem>_case1 .. <stem>_case5, each with cases [N]
    gate_relaxation: str = "none"  # mmen only: "soft" trains the main gate jointly (see train/modules.py)


@dataclass
class DriveConfig:
    """Closed-loop driving (``make drive``, docs/design.md section 8b): episodes, schedules, interventions."""

    starts_per_map: int = 2  # seeded start poses per test map; every schedule drives from each
    duration_s: float = 20.0  # an episode's length (it ends earlier at the end of the route)
    takeover_s: float = 3.0  # the expert drives this long after each intervention
    clearance_m: float = 0.3  # rig or rear axle closer to a wall or obstacle: an intervention
    heading_limit_deg: float = 45.0  # heading further off the path's direction than this: an intervention
    mixed_lo_s: float = 4.0  # mixed schedules: a new failure case every lo..hi seconds
    mixed_hi_s: float = 8.0
    seed: int = 0  # start poses and failure schedules (the same for every network and training seed)


@dataclass
class RobustnessConfig:
    """Corruptions beyond zeroing (``make robustness``, docs/design.md section 8c)."""

    test_samples: int | None = None  # measure on this many test samples spread evenly over the split; None: all


@dataclass
class Profile:
    name: str = "tiny"
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    robustness: RobustnessConfig = field(default_factory=RobustnessConfig)


STAGES_DIR = EXPERIMENTS / "stages"  # the main matrix
ABLATIONS_DIR = EXPERIMENTS / "ablations"  # the paper's ablations, beside the matrix (``make ablations``)
CHECKS_DIR = EXPERIMENTS / "checks"  # the suite's own checks, e.g. bf16 against fp32 (``make table-precision``)
DIAGNOSIS_DIR = EXPERIMENTS / "diagnosis"  # what explains the results (``make diagnose``)
STAGE_DIRS = {"matrix": STAGES_DIR, "ablations": ABLATIONS_DIR, "checks": CHECKS_DIR, "diagnosis": DIAGNOSIS_DIR}
OBJECTIVES = ("regress", "distill_lidar_gate", "distill_main_gate", "diagnose")
RELAXATIONS = ("none", "soft")
LR_SCHEDULES = ("constant", "cosine")


def _read_yaml(path: Path) -> dict:
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: malformed YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return raw


def list_profiles() -> list[str]:
    return sorted(p.stem for p in PROFILES_DIR.glob("*.yaml"))


def load_profile(name: str) -> Profile:
    path = PROFILES_DIR / f"{name}.yaml"
    if not path.is_file():
        raise ConfigError(f"unknown PROFILE {name!r}: expected one of {list_profiles()} (files in {PROFILES_DIR})")
    raw = _read_yaml(path)
    raw.setdefault("name", name)
    profile = from_dict(Profile, raw, str(path))
    assert isinstance(profile, Profile)
    if profile.name != name:
        raise ConfigError(f"{path}: name {profile.name!r} differs from the file name {name!r}")
    return profile


def _stage_files() -> dict[str, Path]:
    """Stage file stem -> path, over every folder of ``STAGE_DIRS`` (stems are unique)."""
    files: dict[str, Path] = {}
    for d in STAGE_DIRS.values():
        for p in sorted(d.glob("*.yaml")):
            if p.stem in files:
                raise ConfigError(f"{p}: stage {p.stem!r} is also defined in {files[p.stem]}")
            files[p.stem] = p
    return files


def _stage_raw(path: Path, files: dict[str, Path], seen: tuple[str, ...] = ()) -> dict:
    """A stage file's mapping, on top of the file it ``extends`` (an ablation sets only what it changes)."""
    raw = _read_yaml(path)
    base = raw.pop("extends", None)
    if base is None:
        return raw
    if base not in files or base in seen:
        raise ConfigError(f"{path}.extends: {base!r} is not another stage file (expected one of {sorted(files)})")
    return _stage_raw(files[base], files, (*seen, path.stem)) | raw


def _split_case(stage: str, files: dict[str, Path]) -> tuple[str, int | None]:
    stem, sep, n = stage.rpartition("_case")
    if sep and n in {"1", "2", "3", "4", "5"} and stem in files:
        return stem, int(n)
    return stage, None


def stage_description(stage: str) -> str:
    """What a stage is for, from its file's leading comment (its MLflow run's description)."""
    files = _stage_files()
    base, case = _split_case(stage, files)
    if base not in files:
        return ""
    lines = []
    for line in files[base].read_text().splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(lines) + (f" (this run: case {case})" if case is not None else "")


def load_stage(stage: str) -> StageConfig:
    """``experiments/{stages,ablations,checks,diagnosis}/<stage>.yaml``; a ``per_case`` file ``X`` gives
    ``X_case1`` .. ``X_case5``."""
    files = _stage_files()
    base, case = _split_case(stage, files)
    path = files.get(base)
    cfg = from_dict(StageConfig, _stage_raw(path, files), str(path)) if path is not None else None
    if cfg is None or cfg.per_case != (case is not None):
        known = [s for which in STAGE_DIRS for s in list_stages(which)]
        raise ConfigError(f"unknown stage {stage!r}: expected one of {known}")
    assert isinstance(cfg, StageConfig)
    if case is not None:
        cfg.cases = [case]
    if cfg.objective not in OBJECTIVES:
        raise ConfigError(f"{path}.objective: {cfg.objective!r} is not one of {', '.join(OBJECTIVES)}")
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise ConfigError(f"{path}.lr_schedule: {cfg.lr_schedule!r} is not one of {', '.join(LR_SCHEDULES)}")
    if cfg.gate_relaxation not in RELAXATIONS or (cfg.gate_relaxation != "none" and cfg.network != "mmen"):
        raise ConfigError(f"{path}.gate_relaxation: {cfg.gate_relaxation!r} (expected 'none', or 'soft' for "
                          "network mmen)")
    return cfg


def list_stages(which: str = "matrix", strict: bool = True) -> list[str]:
    """Every stage of one folder of ``STAGE_DIRS`` (``which``: matrix, ablations, checks or diagnosis), per-case
    files expanded.

    ``strict=False`` (what a running stage asks, e.g. for its tags) lists a malformed file under its own
    name instead of refusing, so that it breaks only the stages that read it.
    """
    folder = STAGE_DIRS[which]
    files = _stage_files()
    out = []
    for p in sorted(folder.glob("*.yaml")):
        try:
            per_case = bool(_stage_raw(p, files).get("per_case", False))
        except ConfigError:
            if strict:
                raise
            per_case = False
        out += [f"{p.stem}_case{n}" for n in range(1, 6)] if per_case else [p.stem]
    return out
