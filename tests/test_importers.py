"""Importers: bags written here with rosbags' writers (ROS1, ROS2 sqlite3 and mcap), holding
synthetic clouds whose depth map is known, convert into exactly the expected arrays."""

from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from mmx_bench.cli import main as data_main
from mmx_bench.data.importers import depthmap
from mmx_bench.data.importers.common import InputError, SteerSpec
from mmx_bench.data.importers.rosbag import BagOptions, read_bag
from mmx_bench.data.importers.sync import synchronise
from mmx_bench.data.validate import validate_dataset

TOPICS = ["/cam/left", "/cam/center", "/cam/right"]
LIDAR, STEER = "/velodyne_points", "/steer"
MAX_R = 50.0
T0 = 1_700_000_000.0
# steering values (ROS sign, positive-left) cycling through the paper's 7 bins
STEER_CYCLE = np.array([0.9, 0.5, 0.1, 0.0, -0.1, -0.5, -0.9], dtype=np.float32)


# --- synthetic sensors ---------------------------------------------------------------------
def cell_point(row: int, col: int, rng: float) -> np.ndarray:
    """A point at the centre of depth-map cell (row, col) at range ``rng``."""
    az = np.radians(90 - 0.4 * (col + 0.5))
    el = np.radians(15 - 2 * row)
    return rng * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def frame_cloud(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points, intensities, laser-id rings and the expected [2, 16, 450] map of frame k."""
    cells = [(0, 0, 2.0 + k % 5, 40.0), (15, 449, 10.0, 200.0), (7, 225, 80.0, 300.0), (3, 100 + k, 5.0, 0.0)]
    pts, inten, exp = [], [], np.zeros((2, 16, 450), np.float32)
    for r, c, d, i in cells:
        pts.append(cell_point(r, c, d))
        inten.append(i)
        exp[:, r, c] = [min(d / MAX_R, 1.0), min(i / 255.0, 1.0)]
    pts += [cell_point(0, 0, 30.0), cell_point(7, 225, 85.0)]  # farther returns in taken cells: lose
    inten += [255.0, 255.0]
    az, el1 = np.radians(150), np.radians(1)  # behind the sensor (on the +1 deg ring): dropped
    pts.append(np.array([np.cos(el1) * np.cos(az), np.cos(el1) * np.sin(az), np.sin(el1)]) * 3)
    inten.append(99.0)
    pts, inten = np.array(pts), np.array(inten)
    el = np.rint(depthmap.elevation_deg(pts))
    laser = np.array([int(np.flatnonzero(depthmap.VLP16_LASER_ELEV_DEG == e)[0]) for e in el])
    return pts, inten, laser, exp


def frame_image(k: int, cam: int) -> np.ndarray:
    """RGB [240, 384, 3], constant over 2x2 blocks, so the 2x area downscale is exact."""
    yy, xx = np.mgrid[0:120, 0:192]
    small = np.stack([(xx + 7 * k) % 256, (yy * 2 + 50 * cam) % 256, np.full_like(xx, 40 * cam + k)], -1)
    return np.repeat(np.repeat(small.astype(np.uint8), 2, 0), 2, 1)


def expected_cams(k: int) -> np.ndarray:
    return np.stack([frame_image(k, c)[::2, ::2].transpose(2, 0, 1) for c in range(3)])


# --- bag writing -----------------------------------------------------------------------------
def cloud_msg(ts, header, k: int, ring: bool = True, intensity: bool = True):
    PF = ts.types["sensor_msgs/msg/PointField"]
    pts, inten, laser, _ = frame_cloud(k)
    cols = [("x", pts[:, 0], 7, "<f4"), ("y", pts[:, 1], 7, "<f4"), ("z", pts[:, 2], 7, "<f4")]
    if intensity:
        cols.append(("intensity", inten, 7, "<f4"))
    if ring:
        cols.append(("ring", laser, 4, "<u2"))
    dtype = np.dtype({"names": [c[0] for c in cols], "formats": [c[3] for c in cols],
                      "offsets": [4 * i for i in range(len(cols))], "itemsize": 32})  # padded points
    rec = np.zeros(len(pts), dtype)
    for name, v, _, _ in cols:
        rec[name] = v
    fields = [PF(name=n, offset=4 * i, datatype=dt, count=1) for i, (n, _, dt, _) in enumerate(cols)]
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=len(pts), fields=fields, is_bigendian=False, point_step=32,
        row_step=32 * len(pts), data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)


def image_msg(ts, header, k: int, cam: int):
    rgb = frame_image(k, cam)
    if cam == 2:  # the right camera as a PNG CompressedImage
        from PIL import Image
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="PNG")
        return ts.types["sensor_msgs/msg/CompressedImage"](header=header, format="png",
                                                           data=np.frombuffer(buf.getvalue(), np.uint8))
    enc, img = ("bgr8", rgb[..., ::-1]) if cam == 0 else ("rgb8", rgb)
    return ts.types["sensor_msgs/msg/Image"](header=header, height=240, width=384, encoding=enc, is_bigendian=0,
                                             step=384 * 3, data=np.ascontiguousarray(img).reshape(-1))


def write_bag(path: Path, kind: str = "ros1", frames: int = 20, t0: float = T0, steer: str = "float32",
              ring: bool = True, intensity: bool = True, lidar_type: str = "cloud", skip_lidar: set = frozenset(),
              empty: bool = False) -> Path:
    """Cameras and LiDAR at 10 Hz (frame k at t0 + 0.1 k), steering at 20 Hz."""
    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    T = ts.types
    if kind == "ros1":
        w = Writer1(path)
    else:
        w = Writer2(path, version=9,
                    storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3)
    ser = ts.serialize_ros1 if kind == "ros1" else ts.serialize_cdr
    steer_type = {"float32": "std_msgs/msg/Float32", "joy": "sensor_msgs/msg/Joy"}[steer]
    lidar_msgtype = "sensor_msgs/msg/PointCloud2" if lidar_type == "cloud" else "sensor_msgs/msg/Image"
    with w:
        cams = [w.add_connection(t, "sensor_msgs/msg/CompressedImage" if i == 2 else "sensor_msgs/msg/Image",
                                 typestore=ts) for i, t in enumerate(TOPICS)]
        lid = w.add_connection(LIDAR, lidar_msgtype, typestore=ts)
        st = w.add_connection(STEER, steer_type, typestore=ts)
        if empty:
            return path
        for k in range(frames):
            t = t0 + 0.1 * k
            ns = round(t * 1e9)
            sec, nsec = divmod(ns, 10**9)
            hdr = T["std_msgs/msg/Header"](**({"seq": k} if kind == "ros1" else {}),
                                           stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                           frame_id="base")
            for i, c in enumerate(cams):
                w.write(c, ns, ser(image_msg(ts, hdr, k, i), c.msgtype))
            if k not in skip_lidar:
                msg = cloud_msg(ts, hdr, k, ring, intensity) if lidar_type == "cloud" else image_msg(ts, hdr, k, 0)
                w.write(lid, ns, ser(msg, lid.msgtype))
            for half in range(2):
                v = float(STEER_CYCLE[(2 * k + half) % 7])
                sns = ns + half * 50_000_000
                if steer == "float32":
                    m = T["std_msgs/msg/Float32"](data=v)
                else:
                    m = T["sensor_msgs/msg/Joy"](header=hdr, axes=np.array([0.3, v], np.float32),
                                                 buttons=np.array([], np.int32))
                    if half:  # the Joy's header stamp must follow the message time
                        s2, n2 = divmod(sns, 10**9)
                        m.header = T["std_msgs/msg/Header"](**({"seq": k} if kind == "ros1" else {}),
                                                            stamp=T["builtin_interfaces/msg/Time"](sec=s2, nanosec=n2),
                                                            frame_id="base")
                w.write(st, sns, ser(m, st.msgtype))
    return path


def bag_args(bags, out, *extra, figures: bool = False) -> list[str]:
    return ["data", "import-bag", *map(str, bags), "--camera-topics", *TOPICS, "--lidar-topic", LIDAR,
            "--steer-topic", STEER, "--max-range-m", str(MAX_R), "--out", str(out),
            *([] if figures else ["--no-figures"]), *extra]


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    rc = data_main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# --- the depth map -----------------------------------------------------------------------------
def test_depth_map_columns_rows_nearest_and_clipping():
    # exact column boundaries: azimuth 90 is column 0, 89.6 column 1, -90 is dropped (behind)
    def at(az_deg):
        a = np.radians(az_deg)
        return [np.cos(a) * 4, np.sin(a) * 4, 0.0]
    pts = np.array([at(90.0), at(89.6), at(-90.0), at(-89.8), at(135.0), cell_point(15, 10, 120.0)])
    rows = np.array([7, 7, 7, 7, 7, 15])
    m = depthmap.depth_map(pts, np.array([10, 20, 30, 40, 50, 999.0]), rows, MAX_R)
    nz = sorted(zip(*np.nonzero(m[0]), strict=True))
    assert nz == [(7, 0), (7, 1), (7, 449), (15, 10)]
    assert m[1, 7, 0] == np.float32(10 / 255) and m[1, 7, 1] == np.float32(20 / 255)
    assert m[1, 7, 449] == np.float32(40 / 255)
    assert m[0, 15, 10] == 1.0 and m[1, 15, 10] == 1.0  # clipped range and reflectivity
    assert m[0, 7, 0] == np.float32(4 / MAX_R)
    # nearest wins regardless of the points' order
    p2 = np.array([cell_point(3, 3, 9.0), cell_point(3, 3, 4.0), cell_point(3, 3, 6.0)])
    m2 = depthmap.depth_map(p2, np.array([1.0, 2.0, 3.0]), depthmap.rows_from_elevation(p2), MAX_R)
    assert m2[0, 3, 3] == np.float32(4 / MAX_R) and m2[1, 3, 3] == np.float32(2 / 255)
    assert np.count_nonzero(m2) == 2


def test_ring_orders():
    lasers = np.arange(16)
    # laser order: laser 15 is +15 deg (row 0), laser 0 is -15 deg (row 15), laser 1 is +1 deg (row 7)
    assert depthmap.rows_from_ring(lasers, "laser")[[15, 0, 1]].tolist() == [0, 15, 7]
    assert depthmap.rows_from_ring(lasers, "bottom-up")[[0, 15]].tolist() == [15, 0]
    pts, _, laser, _ = frame_cloud(0)
    front = pts[:-1]
    assert depthmap.detect_ring_order(front, laser[:-1]) == "laser"
    rows = depthmap.rows_from_elevation(front)
    bottom_up = 15 - rows  # what the ROS velodyne driver would call these rings
    assert depthmap.detect_ring_order(front, bottom_up) == "bottom-up"


def test_sync_keeps_nearest_and_counts_drops():
    t = np.arange(0, 2.01, 0.1)  # 10 Hz over 2 s -> 11 ticks at 5 Hz
    cams = t + 0.01
    lidar = np.delete(t, [4, 5])  # a gap around t = 0.4-0.5: the tick at 0.4 has no LiDAR within 0.06
    res = synchronise({"left": cams, "lidar": lidar, "steer": t[::-1].copy()}, 5.0, 0.06)
    assert res.n_ticks == 11 and res.n_kept == 10 and dict(res.missing) == {"lidar": 1}
    assert np.allclose(res.ticks, np.delete(np.arange(0, 2.01, 0.2), 2))
    assert np.allclose(t[::-1][res.picks["steer"]], res.ticks)  # indices into the stamps as given (unsorted)
    with pytest.raises(ValueError, match="half the tick period"):
        synchronise({"a": t}, 5.0, 0.1)


def test_steer_normalisation():
    y, clipped = SteerSpec(lo=-0.4, hi=0.4).normalise(np.array([0.4, -0.4, 0.0, 0.2, 0.8]))
    assert y.tolist() == [-1.0, 1.0, 0.0, -0.5, -1.0] and clipped == 1  # positive-left flipped to +1 = right
    assert not np.signbit(y[2])
    y, _ = SteerSpec(sign=1.0, deadband=0.05).normalise(np.array([0.04, -0.3]))
    assert y.tolist() == [0.0, np.float32(-0.3)]


# --- bags -> datasets -----------------------------------------------------------------------------
def check_frames(ds, split: str, ks: list[int]) -> None:
    sp = ds.split(split)
    assert len(sp) == len(ks)
    for row, k in enumerate(ks):
        _, _, _, exp = frame_cloud(k)
        np.testing.assert_array_equal(np.asarray(sp.lidar[row]), exp.astype(np.float16))
        np.testing.assert_array_equal(np.asarray(sp.cams[row]), expected_cams(k))
        assert sp.steer[row] == -STEER_CYCLE[(2 * k) % 7]  # the paper's sign
        assert sp.time[row] == pytest.approx(T0 + 0.1 * k, abs=1e-6)


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_import_bag_exact(tmp_path, capsys, kind):
    bag = write_bag(tmp_path / ("rec.bag" if kind == "ros1" else f"rec_{kind}"), kind, frames=20,
                    skip_lidar={7}, ring=(kind != "mcap"))  # mcap: no ring field, rows from elevation
    out = tmp_path / "ds"
    rc, stdout, err = run_cli(bag_args([bag], out, "--time-split", "0.5", "0.25"), capsys)
    assert rc == 0, err
    ds = validate_dataset(out)
    # 20 frames over 1.9 s -> ticks at 0, 0.2, ..., 1.8 (10); none is near the missing scan 7
    ks = list(range(0, 20, 2))
    assert {s: len(ds.split(s)) for s in ds.splits} == {"train": 5, "val": 2, "test": 3}
    check_frames(ds, "train", ks[:5])
    check_frames(ds, "val", ks[5:7])
    check_frames(ds, "test", ks[7:])
    src = ds.manifest["source"]
    assert src["recordings"][0]["frames_kept"] == 10 and src["recordings"][0]["frames_dropped"] == 0
    assert src["recordings"][0]["ring_order"] == ("elevation" if kind == "mcap" else "laser")
    assert ds.max_range_m == MAX_R and "kept 10, dropped 0" in stdout


def test_import_drops_unsynchronised_frames_and_joy(tmp_path, capsys):
    bag = write_bag(tmp_path / "joy.bag", "ros1", frames=20, steer="joy", skip_lidar={6})
    out = tmp_path / "ds"
    rc, stdout, err = run_cli(bag_args([bag], out, "--steer-field", "axes[1]"), capsys)
    assert rc == 0, err
    ds = validate_dataset(out)
    rec = ds.manifest["source"]["recordings"][0]
    # the tick at 0.6 s has no scan within 0.06 s (scan 6 missing; 5 and 7 are 0.1 s away)
    assert rec["frames_kept"] == 9 and rec["dropped_missing"] == {"lidar": 1}
    assert "no lidar within tolerance: 1" in stdout
    kept = [k for k in range(0, 20, 2) if k != 6]
    rows = np.concatenate([ds.split(s).time for s in ("train", "val", "test")])
    assert np.allclose(rows, T0 + 0.1 * np.array(kept), atol=1e-6)
    steer = np.concatenate([ds.split(s).steer for s in ("train", "val", "test")])
    assert steer.tolist() == (-STEER_CYCLE[[(2 * k) % 7 for k in kept]]).tolist()


def test_malformed_inputs_name_the_topic(tmp_path, capsys):
    good = write_bag(tmp_path / "good.bag", "ros1", frames=4)

    def err_of(bag, *extra, topics=None):
        args = bag_args([bag], tmp_path / "never", *extra)
        if topics:
            args[args.index("--lidar-topic") + 1] = topics
        rc, _, err = run_cli(args, capsys)
        assert rc == 2 and err.startswith("mmx-bench: error: ") and err.count("\n") == 1, err
        assert not (tmp_path / "never").exists()
        return err

    assert "topic /lidar_missing (lidar) not found" in err_of(good, topics="/lidar_missing")
    wrong = write_bag(tmp_path / "wrong.bag", "ros1", frames=4, lidar_type="image")
    e = err_of(wrong)
    assert f"topic {LIDAR} (lidar) has type sensor_msgs/msg/Image, expected sensor_msgs/msg/PointCloud2" in e
    assert "empty bag" in err_of(write_bag(tmp_path / "empty.bag", "ros1", empty=True))
    e = err_of(write_bag(tmp_path / "noint.bag", "ros1", frames=4, intensity=False))
    assert f"topic {LIDAR}" in e and "no intensity/reflectivity field" in e and "fields: x, y, z, ring" in e
    e = err_of(write_bag(tmp_path / "joy.bag", "ros1", frames=4, steer="joy"))
    assert f"topic {STEER}" in e and "--steer-field" in e
    e = err_of(write_bag(tmp_path / "joy2.bag", "ros1", frames=4, steer="joy"), "--steer-field", "axes[5]")
    assert f"topic {STEER}" in e and "index 5 out of range" in e
    e = err_of(tmp_path / "nope.bag")
    assert "nope.bag: no such bag" in e
    # read_bag itself raises the same one-line DatasetError
    with pytest.raises(InputError, match=r"topic /x \(lidar\) not found"):
        read_bag(good, BagOptions(TOPICS, "/x", STEER, SteerSpec()))


# --- VLP-16 pcap --------------------------------------------------------------------------------
def vlp16_packet(az0_cdeg: int, t_us: int, dist_m: dict[int, float]) -> bytes:
    """A VLP-16 data packet: 12 blocks of 2 firings x 16 lasers; ``dist_m`` laser id -> range."""
    out = b""
    for b in range(12):
        out += struct.pack("<HH", 0xEEFF, (az0_cdeg + 40 * b) % 36000)
        for _ in range(2):
            for laser in range(16):
                out += struct.pack("<HB", int(dist_m.get(laser, 0.0) / 0.002), 100 + laser)
    return out + struct.pack("<IBB", t_us, 0x37, 0x22)


def test_import_pcap(tmp_path, capsys):
    pytest.importorskip("velodyne_decoder")
    import dpkt

    from mmx_bench.data.importers.pcap import pcap_clouds

    pcap = tmp_path / "run.pcap"
    with open(pcap, "wb") as f:
        w = dpkt.pcap.Writer(f)
        t = 0.0
        for _ in range(21):  # 2.1 s of 10 Hz rotations, 75 packets each
            for k in range(75):
                udp = dpkt.udp.UDP(sport=2368, dport=2368, data=vlp16_packet(k * 480, int(t * 1e6), {15: 4.0, 0: 8.0}))
                ip = dpkt.ip.IP(src=b"\xc0\xa8\x01\xc9", dst=b"\xff\xff\xff\xff", p=17, data=udp)
                w.writepkt(bytes(dpkt.ethernet.Ethernet(type=dpkt.ethernet.ETH_TYPE_IP, data=ip)), T0 + t)
                t += 0.1 / 75
    scans = list(pcap_clouds(pcap))
    assert len(scans) >= 19
    for name in ("left", "center", "right"):
        d = tmp_path / name
        d.mkdir()
        for k in range(22):
            from PIL import Image
            Image.fromarray(frame_image(k, 0)).save(d / f"{T0 + 0.1 * k:.3f}.png")
    csv = tmp_path / "steer.csv"
    csv.write_text("time,steer\n" + "".join(f"{T0 + 0.05 * k:.3f},{STEER_CYCLE[k % 7]}\n" for k in range(44)))
    out = tmp_path / "ds"
    rc, _, err = run_cli(["data", "import-pcap", str(pcap), "--camera-dirs", *(str(tmp_path / n) for n in
                          ("left", "center", "right")), "--steer-csv", str(csv), "--max-range-m", "50",
                          "--out", str(out), "--no-figures"], capsys)
    assert rc == 0, err
    ds = validate_dataset(out)
    lid = np.concatenate([np.asarray(ds.split(s).lidar, np.float32) for s in ds.splits])
    assert len(lid) >= 9
    # laser 15 (+15 deg, 4 m) fills row 0, laser 0 (-15 deg, 8 m) row 15, nothing else; the pcap's
    # elevation-ordered ring field and its calibrated geometry give those rows
    assert np.count_nonzero(lid[:, 0, 1:15]) == 0
    assert (lid[:, 0, 0] > 0).mean(1).min() > 0.95 and (lid[:, 0, 15] > 0).mean(1).min() > 0.95
    assert np.allclose(lid[:, 0, 0][lid[:, 0, 0] > 0], 4 / 50, atol=2e-3)
    assert np.allclose(lid[:, 1, 15][lid[:, 1, 15] > 0], 100 / 255, atol=1e-3)
    tr = ds.split("train")
    k = round((tr.time[0] - T0) / 0.1)  # the first 5 Hz tick with a scan near it
    np.testing.assert_array_equal(np.asarray(tr.cams[0]), np.stack([expected_cams(k)[0]] * 3))
    assert tr.steer[0] == -STEER_CYCLE[(2 * k) % 7]


# --- the done criterion: an imported dataset trains ------------------------------------------------
@pytest.mark.slow
def test_imported_bags_train_lidar_only(tmp_path, capsys):
    bags = [write_bag(tmp_path / f"{n}.bag", "ros1", frames=f, t0=T0 + 1000 * i)
            for i, (n, f) in enumerate([("drive_a", 140), ("drive_b", 60), ("drive_c", 60)])]
    ds = tmp_path / "imported"
    rc, stdout, err = run_cli(bag_args(bags, ds, "--val-bag", "drive_b.bag", "--test-bag", "drive_c.bag",
                                       figures=True), capsys)
    assert rc == 0, err
    assert (ds / "figures" / "montage_test.png").is_file() and (ds / "figures" / "steering_histogram.png").is_file()
    d = validate_dataset(ds)
    assert {s: len(d.split(s)) for s in d.splits} == {"train": 70, "val": 30, "test": 30}
    assert "train steering bins" in stdout
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/mlflow.db",
           "MMX_RUNS_DIR": str(tmp_path / "runs"), "MMX_RESULTS_DIR": str(tmp_path / "results"), "MMX_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "mmx_bench", "train", "lidar_only", "--profile", "tiny",
                        "--data", str(ds)], env=env, capture_output=True, text=True, timeout=300,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert list((tmp_path / "runs").rglob("lidar_only*.pt")), "no checkpoint written"


def test_an_empty_bag_folder_or_a_short_pcap_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "empty_bag").mkdir()
    rc, _, err = run_cli(bag_args([tmp_path / "empty_bag"], tmp_path / "never"), capsys)
    assert rc == 2 and "empty_bag: not a readable ROS1/ROS2 bag" in err and err.count("\n") == 1, err
    for name, data in (("zero.pcap", b""), ("short.pcap", b"x" * 18)):
        (tmp_path / name).write_bytes(data)
        for d in ("l", "c", "r"):
            (tmp_path / d).mkdir(exist_ok=True)
        (tmp_path / "steer.csv").write_text("time,steer\n")
        rc, _, err = run_cli(["data", "import-pcap", str(tmp_path / name), "--camera-dirs", *(str(tmp_path / d)
                              for d in ("l", "c", "r")), "--steer-csv", str(tmp_path / "steer.csv"),
                              "--out", str(tmp_path / "never")], capsys)
        assert rc == 2 and f"{name}: not a readable VLP16 pcap" in err and err.count("\n") == 1, err
    assert not (tmp_path / "never").exists()
