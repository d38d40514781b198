"""``mmx-bench data simulate | steering | expert-drive | validate | show | import-bag | import-pcap``."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from mmx_bench.config import ConfigError, DataConfig, SimConfig, data_root, load_profile
from mmx_bench.typed import check_ranges


def _simulate(args: argparse.Namespace) -> int:
    from mmx_bench.sim.generate import simulate_dataset

    cfg = load_profile(args.profile).data if args.profile else DataConfig()
    for key in ("train", "val", "test", "seed", "maps_train", "maps_val", "maps_test"):
        if getattr(args, key) is not None:
            setattr(cfg, key, getattr(args, key))
    cfg.sim = sim_overrides(cfg.sim, args.sim)
    out = Path(args.out) if args.out else data_root() / (args.profile or "custom")
    path = simulate_dataset(out, cfg, workers=args.workers, progress=not args.quiet, overwrite=args.overwrite)
    print(path)
    return 0


def sim_override(sim: SimConfig, item: str) -> SimConfig:
    """``sim`` with one ``KEY=VALUE`` of :class:`SimConfig` replaced, refusing an unknown key or a bad value."""
    key, sep, value = item.partition("=")
    fields = {f.name: f for f in dataclasses.fields(SimConfig)}
    if not sep or key not in fields:
        raise ConfigError(f"--sim {item!r}: expected KEY=VALUE with KEY one of {sorted(fields)}")
    try:
        number = float(value)
    except ValueError:
        raise ConfigError(f"--sim {item!r}: {value!r} is not a number") from None
    out = dataclasses.replace(sim, **{key: number})
    check_ranges(out, f"--sim {item!r}: sim")
    return out


def sim_overrides(sim: SimConfig, items: list[str] | None) -> SimConfig:
    """``sim`` with every ``--sim KEY=VALUE`` of ``items`` applied in order."""
    for item in items or []:
        sim = sim_override(sim, item)
    return sim


def _steering(args: argparse.Namespace) -> int:
    """The expert's steering histogram for a profile's maps, driven without rendering (seconds), and the
    habits' floor under every network's MSE."""
    from mmx_bench.data.bins import STEER_BINS, bin_counts, distance_from_paper
    from mmx_bench.sim.driver import habit_floor
    from mmx_bench.sim.generate import expert_drives

    cfg = load_profile(args.profile).data
    cfg.sim = sim_overrides(cfg.sim, args.sim)
    steer, demand = expert_drives(cfg, args.split)
    share = bin_counts(steer) / max(len(steer), 1)
    print(" | ".join(f"{b.label} {100 * f:.1f}%" for b, f in zip(STEER_BINS, share, strict=True))
          + f" | total variation vs the paper {distance_from_paper(steer):.3f}")
    print(f"label variance {steer.var():.4f}; habits' floor (MSE about the mean label given the demand) "
          f"{habit_floor(steer, demand):.4f}")
    return 0


def _expert_drive(args: argparse.Namespace) -> int:
    """The expert alone in closed loop on a profile's maps, without rendering: its interventions and where."""
    from mmx_bench.drive.episodes import DriveMap, plan_episodes
    from mmx_bench.drive.expert import expert_logs, least_clearance, where_it_intervened
    from mmx_bench.drive.metrics import summarise
    from mmx_bench.sim.generate import split_maps

    profile = load_profile(args.profile)
    cfg = profile.data
    cfg.sim = sim_overrides(cfg.sim, args.sim)
    drive_cfg = profile.drive
    if args.starts is not None:
        drive_cfg = dataclasses.replace(drive_cfg, starts_per_map=args.starts)
    if args.seconds is not None:
        drive_cfg = dataclasses.replace(drive_cfg, duration_s=args.seconds)
    if drive_cfg.starts_per_map < 1 or not drive_cfg.duration_s > 0:
        raise ConfigError(f"expert-drive: --starts must be at least 1 and --seconds above 0 (got "
                          f"{drive_cfg.starts_per_map} and {drive_cfg.duration_s:g})")
    maps = [DriveMap(w, pace) for w, pace in split_maps(cfg, args.split)]
    episodes = [e for e in plan_episodes(maps, drive_cfg) if e.schedule.name == "case0"]
    logs = expert_logs(maps, episodes, drive_cfg, cfg.sim)
    s = summarise(logs, drive_cfg.takeover_s)
    places = ", ".join(f"{n} {k}" for k, n in sorted(where_it_intervened(maps, logs).items())) or "none"
    print(f"{args.split}: {len(logs)} episodes of {drive_cfg.duration_s:g} s on {len(maps)} maps, "
          f"{s['distance_m'] / 1000:.2f} km; interventions {s['interventions']:.0f} ({places}); "
          f"collisions {s['collisions']:.0f}; least clearance {least_clearance(maps, logs):.2f} m "
          f"(drive.clearance_m {drive_cfg.clearance_m:g})")
    return 0


def _validate(args: argparse.Namespace) -> int:
    from mmx_bench.data.bins import bin_counts
    from mmx_bench.data.validate import validate_dataset

    ds = validate_dataset(args.path)
    sizes = ", ".join(f"{s} {len(ds.split(s))}" for s in ds.splits)
    bins = "/".join(str(c) for c in bin_counts(ds.split("train").steer)) if "train" in ds.splits else "-"
    print(f"ok: {ds.path} format {ds.manifest['format_version']}, {sizes}; train steering bins {bins}; "
          f"max_range_m {ds.max_range_m:g}; fingerprint {ds.fingerprint[:16]}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from mmx_bench.data.format import open_dataset
    from mmx_bench.data.show import histogram, montage

    ds = open_dataset(args.path)
    out = Path(args.out) if args.out else ds.path / "figures"
    for p in (montage(ds, args.split, out / f"montage_{args.split}.png", args.frames),
              histogram(ds, out / "steering_histogram.png")):
        print(p)
    return 0


def add_data_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``data`` with its subcommands; each sets ``func(args) -> exit code``."""
    p = subparsers.add_parser("data", help="simulate, validate and look at datasets")
    sub = p.add_subparsers(dest="data_command", required=True)

    sim = sub.add_parser("simulate", help="simulate a dataset (indoor corridors, the paper's sensors)")
    sim.add_argument("--profile", help="take sizes and seed from experiments/profiles/NAME.yaml")
    for key in ("train", "val", "test", "seed", "maps_train", "maps_val", "maps_test"):
        sim.add_argument(f"--{key.replace('_', '-')}", dest=key, type=int, help=f"override data.{key}")
    sim.add_argument("--sim", action="append", metavar="KEY=VALUE",
                     help="override a world / driver setting (config.SimConfig), e.g. look_ahead_scale=2")
    sim.add_argument("--out", help="output folder (default data/<profile>)")
    sim.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    sim.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=_simulate)

    st = sub.add_parser("steering", help="the expert's steering histogram for a profile, without rendering")
    st.add_argument("--profile", default="cpu")
    st.add_argument("--split", default="train", choices=["train", "val", "test"])
    st.add_argument("--sim", action="append", metavar="KEY=VALUE", help="override a world / driver setting")
    st.set_defaults(func=_steering)

    ex = sub.add_parser("expert-drive", help="the expert alone in closed loop on a profile's maps, without rendering: "
                        "its own interventions and where they happen")
    ex.add_argument("--profile", default="cpu")
    ex.add_argument("--split", default="test", choices=["train", "val", "test"])
    ex.add_argument("--starts", type=int, help="start poses per map (default: the profile's drive.starts_per_map)")
    ex.add_argument("--seconds", type=float, help="episode length (default: the profile's drive.duration_s)")
    ex.add_argument("--sim", action="append", metavar="KEY=VALUE", help="override a world / driver setting")
    ex.set_defaults(func=_expert_drive)

    val = sub.add_parser("validate", help="check a dataset; explains the first fault")
    val.add_argument("path")
    val.set_defaults(func=_validate)

    show = sub.add_parser("show", help="write a montage and a steering histogram (PNG)")
    show.add_argument("path")
    show.add_argument("--split", default="test")
    show.add_argument("--out", help="folder for the PNGs (default PATH/figures)")
    show.add_argument("--frames", type=int, default=6)
    show.set_defaults(func=_show)

    from mmx_bench.data.importers.cli import add_import_commands

    add_import_commands(sub)

