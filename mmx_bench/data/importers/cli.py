"""The importers' command line: ``mmx-bench data import-bag`` and ``mmx-bench data import-pcap``."""

from __future__ import annotations

import argparse

DEFAULT_MAX_RANGE_M = 100.0  # a VLP-16's rated range


def _common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument("--steer-range", nargs=2, type=float, metavar=("MIN", "MAX"),
                   help="raw steering values meaning full left / full right before the sign (default -1 1 for "
                        "Float32/Joy; required for physical units such as ackermann steering_angle)")
    p.add_argument("--steer-sign", type=float, choices=(-1.0, 1.0), default=-1.0,
                   help="multiply the normalised value by this: -1 (default) flips ROS's positive-left to the "
                        "paper's +1 = right; +1 if your values are already positive-right")
    p.add_argument("--steer-deadband", type=float, default=0.0,
                   help="normalised |steer| below this becomes exactly 0 (the 'straight' bin); default 0")
    p.add_argument("--max-range-m", type=float, default=DEFAULT_MAX_RANGE_M,
                   help=f"range that maps to 1.0 in the depth map (default {DEFAULT_MAX_RANGE_M:g}, a VLP-16)")
    p.add_argument("--rate-hz", type=float, default=5.0, help="frames per second kept (default 5, the paper's)")
    p.add_argument("--tolerance", type=float, default=0.06,
                   help="seconds a message may be from its 5 Hz tick, else the frame is dropped (default 0.06; "
                        "must be under half the tick period)")
    p.add_argument("--time-split", nargs=2, type=float, default=(0.7, 0.15), metavar=("TRAIN", "VAL"),
                   help="(import-bag: without --val-bag/--test-bag) fractions of each recording's time for train and val, "
                        "in that order; the rest is test (default 0.7 0.15)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--no-figures", action="store_true", help="skip the montage and the steering histogram")


def _steer_spec(args: argparse.Namespace):
    from mmx_bench.data.importers.common import SteerSpec

    lo, hi = args.steer_range or (-1.0, 1.0)
    return SteerSpec(lo=lo, hi=hi, sign=args.steer_sign, deadband=args.steer_deadband)


def _finish(args: argparse.Namespace, recs: list, source: dict) -> int:
    from mmx_bench.data.importers.common import SplitSpec, import_recordings
    from mmx_bench.sensors import geometry

    splits = SplitSpec(val=args.val_bag, test=args.test_bag, train_frac=args.time_split[0],
                       val_frac=args.time_split[1])
    source |= {"rate_hz": args.rate_hz, "tolerance_s": args.tolerance,
               "split": "by recording" if splits.by_recording else f"by time {list(args.time_split)}",
               "steer": {"range": list(args.steer_range or (-1.0, 1.0)), "sign": args.steer_sign,
                         "deadband": args.steer_deadband}}
    report = import_recordings(recs, args.out, splits, geometry(args.max_range_m), source,
                               rate_hz=args.rate_hz, tolerance_s=args.tolerance, overwrite=args.overwrite,
                               figures=not args.no_figures)
    print("\n".join(report.lines()))
    return 0


def _import_bag(args: argparse.Namespace) -> int:
    from mmx_bench.data.importers.rosbag import BagOptions, read_bag

    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise ValueError("import-bag needs the rosbags package: pip install 'rosbags==0.11.9' "
                         "(or pip install -e '.[ros]')") from None
    opt = BagOptions(camera_topics=args.camera_topics, lidar_topic=args.lidar_topic, steer_topic=args.steer_topic,
                     steer=_steer_spec(args), steer_field=args.steer_field,
                     steer_range_given=args.steer_range is not None, max_range_m=args.max_range_m,
                     ring_order=args.ring_order, intensity_field=args.intensity_field, stamps=args.stamps)
    recs = [read_bag(b, opt) for b in args.bags]
    return _finish(args, recs, {"importer": "import-bag", "bags": [r.name for r in recs], "topics": opt.topics(),
                                "ring_order": args.ring_order, "stamps": args.stamps})


def _import_pcap(args: argparse.Namespace) -> int:
    from mmx_bench.data.importers.pcap import read_pcap_recording

    # one capture per call (its cameras and CSV go with it), so the split is by time
    recs = [read_pcap_recording(args.pcap, args.camera_dirs, args.steer_csv, _steer_spec(args), args.max_range_m,
                                args.model)]
    return _finish(args, recs, {"importer": "import-pcap", "pcaps": [r.name for r in recs]})


def add_import_commands(data_subparsers: argparse._SubParsersAction) -> None:
    """Add ``import-bag`` and ``import-pcap`` to ``mmx-bench data`` (whose errors ``mmx_bench.cli.main`` prints in
    one line)."""
    from mmx_bench.data.importers.depthmap import RING_ORDERS

    bag = data_subparsers.add_parser("import-bag", help="import ROS1 .bag / ROS2 (.db3, .mcap) recordings",
                                     description="Convert ROS bags into a dataset with the paper's pre-processing "
                                                 "(docs/importing.md).")
    bag.add_argument("bags", nargs="+", metavar="BAG", help="ROS1 .bag files, ROS2 bag folders, .db3 or .mcap files")
    bag.add_argument("--camera-topics", nargs=3, required=True, metavar=("LEFT", "CENTER", "RIGHT"),
                     help="sensor_msgs/Image or CompressedImage topics, left center right")
    bag.add_argument("--lidar-topic", required=True, help="sensor_msgs/PointCloud2 topic")
    bag.add_argument("--steer-topic", required=True, help="steering topic (Float32, Joy, ackermann, Twist, ...)")
    bag.add_argument("--steer-field", help="field of the steering message (e.g. data, drive.steering_angle, "
                                           "axes[0]); default by message type")
    bag.add_argument("--ring-order", choices=RING_ORDERS, default="auto",
                     help="meaning of the cloud's ring field: auto (detected from elevations), laser (VLP-16 "
                          "firing order), bottom-up (ROS velodyne driver), top-down; rows come from elevation "
                          "when there is no ring field")
    bag.add_argument("--intensity-field", help="cloud field for reflectivity (default intensity, else reflectivity)")
    bag.add_argument("--stamps", choices=("header", "bag"), default="header",
                     help="message times: header stamps where present (default), or the bag's record time")
    bag.add_argument("--val-bag", action="append", default=[], metavar="NAME",
                     help="a recording (file name) for the val split; repeatable. With --val-bag/--test-bag the "
                          "split is by recording, the others train")
    bag.add_argument("--test-bag", action="append", default=[], metavar="NAME", help="a recording for the test split")
    _common_args(bag)
    bag.set_defaults(func=_import_bag)

    pc = data_subparsers.add_parser("import-pcap", help="import a raw VLP-16 pcap with camera folders and a CSV",
                                    description="LiDAR from a Velodyne pcap (velodyne-decoder), cameras from "
                                                "image folders, steering from a CSV (docs/importing.md).")
    pc.add_argument("pcap", metavar="PCAP", help="a VLP-16 packet capture")
    pc.add_argument("--camera-dirs", nargs=3, required=True, metavar=("LEFT", "CENTER", "RIGHT"),
                    help="folders of images named <unix time in seconds>.png|jpg")
    pc.add_argument("--steer-csv", required=True, help="CSV with columns time (unix seconds) and steer (raw)")
    pc.add_argument("--model", default="VLP16", help="velodyne-decoder model name (default VLP16)")
    _common_args(pc)
    # one capture per call, so its split is by time: no --val-bag / --test-bag
    pc.set_defaults(func=_import_pcap, val_bag=[], test_bag=[])
