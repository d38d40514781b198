"""Typed settings from YAML: build a dataclass from a mapping, refusing unknown keys, wrong types and
values outside their range with a one-line error that names the file and the key."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass


class ConfigError(ValueError):
    """A bad profile or stage file; the message names the file and the key."""


def _type_ok(value: object, tp: object) -> bool:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, t) for t in typing.get_args(tp))
    if origin is list:
        (inner,) = typing.get_args(tp)
        return isinstance(value, list) and all(_type_ok(v, inner) for v in value)
    if origin is dict:
        kt, vt = typing.get_args(tp)
        return isinstance(value, dict) and all(_type_ok(k, kt) and _type_ok(v, vt) for k, v in value.items())
    if tp is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    # What is left is a plain class (str, bool, a dataclass ...) for the settings that exist; cast rather than
    # check, so that a typing construct no branch above handles still fails here as isinstance makes it.
    return isinstance(value, typing.cast(type, tp))


@dataclass(frozen=True)
class Range:
    """The values a numeric setting may take: ``lo`` .. ``hi``, ``lo`` itself excluded if ``open_lo``."""

    lo: float = -math.inf
    hi: float = math.inf
    open_lo: bool = False

    def admits(self, v: float) -> bool:
        return math.isfinite(v) and (v > self.lo if self.open_lo else v >= self.lo) and v <= self.hi

    def __str__(self) -> str:
        lo = "" if self.lo == -math.inf else f"{'>' if self.open_lo else '>='} {self.lo:g}"
        hi = "" if self.hi == math.inf else f"<= {self.hi:g}"
        return "a finite number" + (f" {lo}" if lo else "") + (" and" if lo and hi else "") + (f" {hi}" if hi else "")


_POS, _NONNEG, _ONE_UP = Range(0.0, open_lo=True), Range(0.0), Range(1.0)
# Every numeric setting that has a limit; checked when a file loads, so a typo fails before any work.
RANGES: dict[str, dict[str, Range]] = {
    "SimConfig": {"look_ahead_scale": _POS, "swerve_every_s": _NONNEG, "offset_tolerance_m": _NONNEG, "lag_s": _POS,
                  "saturate_above": Range(0.0, 1.0, open_lo=True), "steer_trim": Range(-1.0, 1.0),
                  "camera_noise": _NONNEG, "camera_blur_px": _NONNEG, "wall_floor_contrast": Range(0.0, 1.0),
                  "tolerance_near_obstacles": Range(0.0, 1.0), "plan_horizon_s": _NONNEG,
                  "width_lo": _POS, "width_hi": _POS, "leg_lo": _POS, "leg_hi": _POS,
                  "obstacle_min_leg_m": _NONNEG, "obstacle_margin_m": _NONNEG, "obstacle_every_m": _POS},
    "DataConfig": {"train": _NONNEG, "val": _NONNEG, "test": _NONNEG, "seed": _NONNEG, "maps_train": _ONE_UP,
                   "maps_val": _ONE_UP, "maps_test": _ONE_UP},
    "TrainConfig": {"batch_size": _ONE_UP, "epochs": _ONE_UP, "samples_per_bin": _ONE_UP, "num_nodes": _ONE_UP,
                    "num_workers": _NONNEG, "eval_batch_size": _ONE_UP},
    "DriveConfig": {"starts_per_map": _ONE_UP, "duration_s": _POS, "takeover_s": _POS, "clearance_m": _NONNEG,
                    "heading_limit_deg": Range(0.0, 180.0, open_lo=True), "mixed_lo_s": _POS, "mixed_hi_s": _POS,
                    "seed": _NONNEG},
    "RobustnessConfig": {"test_samples": _ONE_UP},
    "StageConfig": {"lr": _POS, "lr_warmup_epochs": _NONNEG, "alpha": _NONNEG, "beta": _NONNEG, "kd_temperature": _POS,
                    "kd_weight": Range(0.0, 1.0), "sd_lambda": _NONNEG, "epochs": _ONE_UP, "schedule_factor": _ONE_UP,
                    "samples_per_bin": _ONE_UP},
}
# Pairs of settings where the first may not exceed the second.
ORDERED = {"SimConfig": (("width_lo", "width_hi"), ("leg_lo", "leg_hi")),
           "DriveConfig": (("mixed_lo_s", "mixed_hi_s"),)}


def check_ranges(obj: object, where: str) -> None:
    """Refuse a setting of dataclass ``obj`` outside its :data:`RANGES` entry (or a NaN), naming it."""
    name = type(obj).__name__
    for key, rng in RANGES.get(name, {}).items():
        v = getattr(obj, key)
        if v is not None and not rng.admits(float(v)):
            raise ConfigError(f"{where}.{key}: {v!r} (expected {rng})")
    for lo, hi in ORDERED.get(name, ()):
        if getattr(obj, lo) > getattr(obj, hi):
            raise ConfigError(f"{where}: {lo} {getattr(obj, lo):g} > {hi} {getattr(obj, hi):g} (expected {lo} <= {hi})")


def from_dict(cls: type, raw: object, where: str) -> object:
    """Build dataclass ``cls`` from a mapping, refusing unknown keys and wrong types."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in raw.items():
        if key not in names:
            raise ConfigError(f"{where}: unknown key {key!r} (expected one of {sorted(names)})")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = from_dict(tp, value, f"{where}.{key}")
        elif not _type_ok(value, tp):
            raise ConfigError(f"{where}.{key}: {value!r} is not of type {getattr(tp, '__name__', tp)}")
        else:
            kwargs[key] = value
    obj = cls(**kwargs)
    check_ranges(obj, where)
    return obj
