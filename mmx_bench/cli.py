"""The ``mmx-bench`` command line; the Makefile calls it for every target."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mmx_bench.config import REPO_ROOT, ConfigError


def _cmd_networks(args: argparse.Namespace) -> None:
    from mmx_bench.nets import list_networks, network_spec

    for nid in list_networks():
        spec = network_spec(nid)
        rows = ", ".join(f"{r.id} ({r.paper_mflops}M)" for r in spec.rows) or "-"
        print(f"{nid:15s} stage={spec.stage:11s} multimodal={spec.multimodal!s:5s} table3={rows}  {spec.summary}")


def _cmd_flops(args: argparse.Namespace) -> None:
    from mmx_bench import flops

    flops.main(Path(args.out), log=not args.no_mlflow)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mmx-bench", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("networks", help="list the registered networks")
    s.set_defaults(func=_cmd_networks)

    s = sub.add_parser("flops", help="count Table III FLOPs with fvcore; write results/flops.{csv,md}; log to MLflow")
    s.add_argument("--out", default=str(REPO_ROOT / "results"))
    s.add_argument("--no-mlflow", action="store_true", help="do not record runs in MLflow")
    s.set_defaults(func=_cmd_flops)

    try:
        from mmx_bench.data.cli import add_data_commands
    except ImportError:
        pass
    else:
        add_data_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mmx_bench.tracking import TrackingError

    try:
        args.func(args)
    except (ConfigError, TrackingError, ValueError) as e:
        print(f"mmx-bench: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
