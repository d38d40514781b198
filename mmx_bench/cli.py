"""The ``mmx-bench`` command line; the Makefile calls it for every target."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mmx_bench.config import ConfigError, profile_tag, results_root


def _cmd_networks(args: argparse.Namespace) -> None:
    from mmx_bench.nets import list_networks, network_spec

    for nid in list_networks(gates=True):
        spec = network_spec(nid)
        rows = ", ".join(f"{r.id} ({r.paper_mflops if r.paper_mflops is not None else '-'}M)" for r in spec.rows) or "-"
        kind = " (a gate)" if spec.gate else ""
        print(f"{nid:15s} stage={spec.stage:11s} multimodal={spec.multimodal!s:5s} table3={rows}  {spec.summary}{kind}")


def _cmd_flops(args: argparse.Namespace) -> None:
    from mmx_bench import flops

    flops.main(Path(args.out) if args.out else results_root(), log=not args.no_mlflow)


def _cmd_bench(args: argparse.Namespace) -> None:
    from mmx_bench import bench

    bench.main(args)


def _cmd_train(args: argparse.Namespace) -> None:
    from mmx_bench.train.preflight import open_request

    data = Path(args.data) if args.data else None
    req = open_request(args.stage, args.profile, data)  # a bad request is refused before the imports below
    from mmx_bench.train import checkpoints, matrix, runtime, stages

    runtime.threads_from_env()
    tag = profile_tag(args.profile, data)
    seeds = [int(s) for s in args.matrix_seeds.split()] if args.matrix_seeds else [args.seed]
    print(matrix.progress({s: checkpoints.stage_paths(tag, s) for s in seeds}, args.stage, args.seed), flush=True)
    stages.run_stage(args.stage, args.profile, args.seed, data, req)


def _cmd_matrix_rules(args: argparse.Namespace) -> None:
    from mmx_bench.io import atomic_write_text
    from mmx_bench.train import matrix

    atomic_write_text(matrix.MATRIX_MK, matrix.rules())
    print(f"wrote {matrix.MATRIX_MK}")


def _cmd_drive_net(args: argparse.Namespace) -> None:
    from mmx_bench.drive.run import drive_network
    from mmx_bench.train import runtime

    runtime.threads_from_env()
    print("wrote " + str(drive_network(args.network, args.profile, args.seed, Path(args.data) if args.data else None)))


def _cmd_robustness_net(args: argparse.Namespace) -> None:
    from mmx_bench.robust.run import robustness_network
    from mmx_bench.train import runtime

    runtime.threads_from_env()
    print("wrote " + str(robustness_network(args.network, args.profile, args.seed,
                                            Path(args.data) if args.data else None, args.test_samples)))


def _seeds(args: argparse.Namespace) -> list[int] | None:
    """``--seeds "0 1 2"`` as a list; empty = every seed with a run."""
    return [int(x) for x in args.seeds.split()] if args.seeds else None


def _cmd_table(args: argparse.Namespace) -> None:
    from mmx_bench.report.commands import write_report

    tracking_check()
    seeds = _seeds(args)
    paths = write_report(args.which, args.profile, Path(args.data) if args.data else None, seeds, results_root())
    for p in paths:
        if p.suffix == ".md":
            print(p.read_text())
    print("wrote " + ", ".join(str(p) for p in paths))


def _cmd_register(args: argparse.Namespace) -> None:
    from mmx_bench import models

    seeds = _seeds(args)
    for line in models.register(args.profile, seeds, Path(args.data) if args.data else None):
        print(line)


def tracking_check() -> None:
    from mmx_bench.tracking import check_tracking_uri

    check_tracking_uri()


def _cmd_status(args: argparse.Namespace) -> None:
    from mmx_bench.train import status

    try:
        with sys.stdin if args.plan == "-" else open(args.plan) as f:
            plan = status.read_plan(f)
    except OSError as e:
        raise ValueError(f"--plan {args.plan}: cannot read it ({e.strerror}); expected the output of make -n") from None
    seeds = [int(x) for x in args.seeds.split()] or [0]
    print(status.status(plan, profile_tag(args.profile, Path(args.data) if args.data else None), seeds, args.jobs),
          end="")


def _cmd_ui(args: argparse.Namespace) -> None:
    from mmx_bench import ui

    ui.serve(args.port)


def _network_command(sub: argparse._SubParsersAction, name: str, help: str, func, data_help: str,
                     ) -> argparse.ArgumentParser:
    """A subcommand on one trained network of one seed (``NETWORK --profile --seed --data``)."""
    s = sub.add_parser(name, help=help)
    s.add_argument("network")
    s.add_argument("--profile", default="cpu")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--data", help=data_help)
    s.set_defaults(func=func)
    return s


def _add_bench(sub: argparse._SubParsersAction) -> None:
    """``mmx-bench bench``: its many timing options."""
    s = sub.add_parser("bench", help="latency and throughput of every network by batch size: eager, optimized and "
                       "on ONNX Runtime; results/bench.{csv,md}, bench_batch.png; MLflow mmx-bench")
    s.add_argument("--out", default=None, help="default: results/ (MMX_RESULTS_DIR)")
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--batches", default="", help="batch sizes (default: 1 2 4 ... 256; the networks other than "
                   "the baseline and MMEN at the smallest and largest)")
    s.add_argument("--no-onnx", action="store_true", help="leave out the onnxruntime variant (no ONNX export)")
    s.add_argument("--rounds", type=int, default=5, help="interleaved measurement rounds")
    s.add_argument("--min-run-time", type=float, default=0.5, help="seconds per blocked_autorange")
    s.add_argument("--ablation", action="store_true", help="also time each rewrite alone (batch 1, 3 rows)")
    s.add_argument("--profile", default=None, help="take the mixed batch from runs/<profile> (default: any)")
    s.add_argument("--quick", action="store_true", help="few repetitions, batches 1 and 8 (tests)")
    s.add_argument("--no-training", action="store_true", help="skip the training half (samples/s, data path)")
    s.add_argument("--no-mlflow", action="store_true", help="do not record runs in MLflow")
    s.set_defaults(func=_cmd_bench)


def _add_matrix_commands(sub: argparse._SubParsersAction) -> None:
    """The make file's side of the matrix: ``matrix-rules`` writes its rules, ``status`` reads its dry run."""
    s = sub.add_parser("matrix-rules", help="regenerate experiments/matrix.mk from the stage files")
    s.set_defaults(func=_cmd_matrix_rules)

    s = sub.add_parser("status", help="what a make target has finished and has left, from its dry run (make status)")
    s.add_argument("--plan", default="-", help="the output of make -n TARGET (default: standard input)")
    s.add_argument("--profile", default="cpu")
    s.add_argument("--data")
    s.add_argument("--seeds", default="0", help="the seeds of the plan (SEEDS)")
    s.add_argument("--jobs", type=int, default=2, help="make -j for the wall-time estimate")
    s.set_defaults(func=_cmd_status)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mmx-bench", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("networks", help="list the registered networks")
    s.set_defaults(func=_cmd_networks)

    s = sub.add_parser("flops", help="count Table III FLOPs with fvcore; write results/flops.{csv,md}; log to MLflow")
    s.add_argument("--out", default=None, help="default: results/ (MMX_RESULTS_DIR)")
    s.add_argument("--no-mlflow", action="store_true", help="do not record runs in MLflow")
    s.set_defaults(func=_cmd_flops)

    _add_bench(sub)

    s = sub.add_parser("train", help="run one stage of the matrix (train, pick on val, evaluate on test, log)")
    s.add_argument("stage")
    s.add_argument("--profile", default="cpu")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--data", help="a dataset folder instead of data/<profile>")
    s.add_argument("--matrix-seeds", default="", help="the matrix's seeds, for the progress line")
    s.set_defaults(func=_cmd_train)

    _network_command(sub, "drive-net", "drive one trained network of one seed through the closed-loop episodes "
                     "(docs/design.md section 8b); runs in MLflow (mmx.kind drive)", _cmd_drive_net,
                     "a simulated dataset folder instead of data/<profile>")
    s = _network_command(sub, "robustness-net", "evaluate one trained network of one seed under every corruption "
                         "and severity (docs/design.md section 8c); a run in MLflow (mmx.kind robustness)",
                         _cmd_robustness_net, "a dataset folder instead of data/<profile>")
    s.add_argument("--test-samples", type=int, default=None,
                   help="this many test samples, spread evenly over the split (default: the profile's "
                   "robustness.test_samples, else all)")

    from mmx_bench.report.commands import REPORTS

    for which in REPORTS:
        s = sub.add_parser(which, help=f"build {which} from MLflow into results/<profile>/")
        s.add_argument("--profile", default="cpu")
        s.add_argument("--data")
        s.add_argument("--seeds", default="", help="restrict to these seeds (default: every seed with a run)")
        s.set_defaults(func=_cmd_table, which=which)

    s = sub.add_parser("register", help="log every trained network as an MLflow model and register MMEN, BL, NG and "
                       "SD of each seed as mmx-<profile>-<network>")
    s.add_argument("--profile", default="cpu")
    s.add_argument("--data")
    s.add_argument("--seeds", default="", help="these seeds (default: every seed with a run)")
    s.set_defaults(func=_cmd_register)

    _add_matrix_commands(sub)

    s = sub.add_parser("ui", help="serve the MLflow UI on loopback over the same store")
    s.add_argument("--port", type=int, default=5000)
    s.set_defaults(func=_cmd_ui)

    from mmx_bench.data.cli import add_data_commands

    add_data_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mmx_bench.report.tables import IncompleteTable
    from mmx_bench.tracking import TrackingError
    from mmx_bench.train.checkpoints import StageError

    try:
        rc = args.func(args)
    except (ConfigError, TrackingError, StageError, IncompleteTable, ValueError, FloatingPointError) as e:
        print(f"mmx-bench: error: {e}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
