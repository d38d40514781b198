"""Raw VLP-16 packet captures (``.pcap``) -> a dataset, for a LiDAR logged without ROS.

The LiDAR comes from the pcap, decoded into point clouds by ``velodyne-decoder``
(its ``ring`` field is elevation-ordered from the bottom: ring 0 = -15 deg); the
cameras and the steering come from the same host's logs: one image folder per
camera with files named ``<unix time in seconds>.<png|jpg>`` and a CSV with columns
``time,steer``. The pcap's capture times (host clock) are the LiDAR's times, so all
streams share one clock. One pcap is one recording (its own map id and split unit).
"""

from __future__ import annotations

import csv
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from mmx_bench.data.importers import depthmap
from mmx_bench.data.importers.common import CAMS, InputError, Recording, SteerSpec, decode_compressed, resize_rgb

MISSING = ("import-pcap needs the velodyne-decoder package: "
           "pip install 'velodyne-decoder==3.1.0' (or pip install -e '.[ros]')")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _vd():
    try:
        import velodyne_decoder
    except ImportError:
        raise InputError(MISSING) from None
    return velodyne_decoder


def pcap_clouds(path: str | Path, model: str = "VLP16") -> Iterator[tuple[float, dict[str, np.ndarray]]]:
    """(host capture time of the scan, ``{"xyz", "intensity", "ring"}``) per full rotation."""
    vd = _vd()
    cfg = vd.Config(model=getattr(vd.Model, model))
    try:
        for stamp, pts in vd.read_pcap(str(path), cfg):
            f = vd.PointField
            yield float(stamp.host), {"xyz": pts[:, [f.x, f.y, f.z]].astype(np.float64),
                                      "intensity": pts[:, f.intensity].astype(np.float64),
                                      "ring": pts[:, f.ring].astype(np.int64)}
    except Exception as e:  # OSError, ValueError, or dpkt's own (NeedData on an empty or truncated file)
        raise InputError(f"{path}: not a readable {model} pcap ({type(e).__name__}: "
                         f"{(str(e).splitlines() or [''])[0]})") from None


def _image_files(folder: Path) -> tuple[np.ndarray, list[Path]]:
    if not folder.is_dir():
        raise InputError(f"{folder}: no such camera folder")
    files, stamps = [], []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in IMAGE_SUFFIXES:
            try:
                stamps.append(float(p.stem))
            except ValueError:
                raise InputError(f"{p}: camera image names must be <unix time in seconds>{p.suffix}") from None
            files.append(p)
    if not files:
        raise InputError(f"{folder}: no camera images (*.png, *.jpg named by time)")
    return np.array(stamps), files


def _steer_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise InputError(f"{path}: no such steering CSV")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or not {"time", "steer"} <= set(rows[0]):
        raise InputError(f"{path}: steering CSV needs columns 'time' and 'steer' (and at least one row)")
    try:
        return np.array([float(r["time"]) for r in rows]), np.array([float(r["steer"]) for r in rows])
    except ValueError as e:
        raise InputError(f"{path}: field 'time' or 'steer' is not a number ({e})") from None


def read_pcap_recording(pcap: str | Path, camera_dirs: Sequence[str | Path], steer_csv: str | Path,
                        steer: SteerSpec, max_range_m: float = 100.0, model: str = "VLP16") -> Recording:
    pcap = Path(pcap)
    if not pcap.is_file():
        raise InputError(f"{pcap}: no such pcap")
    if len(camera_dirs) != 3:
        raise ValueError(f"--camera-dirs: expected 3 folders (left center right), got {len(camera_dirs)}")
    # pass 1 decodes the whole capture for the scan times; scans are small, so keep their maps
    maps, lidar_t = [], []
    for t, cloud in pcap_clouds(pcap, model):
        lidar_t.append(t)
        rows = depthmap.rows_from_ring(cloud["ring"], "bottom-up")
        maps.append(depthmap.depth_map(cloud["xyz"], cloud["intensity"], rows, max_range_m).astype(np.float16))
    if not maps:
        raise InputError(f"{pcap}: no {model} scans decoded (empty capture or another sensor model)")
    cams = {name: _image_files(Path(d)) for name, d in zip(CAMS, camera_dirs, strict=True)}
    steer_t, raw = _steer_csv(Path(steer_csv))
    values, clipped = steer.normalise(raw)

    def read(picks: dict[str, np.ndarray]) -> Iterator[tuple[str, int, np.ndarray]]:
        for i in picks["lidar"].tolist():
            yield "lidar", i, maps[i].astype(np.float32)
        for name in CAMS:
            for i in picks[name].tolist():
                p = cams[name][1][i]
                yield name, i, resize_rgb(decode_compressed(p.read_bytes(), str(p)))

    stamps = {name: cams[name][0] for name in CAMS} | {"lidar": np.array(lidar_t), "steer": steer_t}
    info = {"pcap_model": model, "camera_dirs": [Path(d).name for d in camera_dirs],
            "steer_csv": Path(steer_csv).name, "messages": {s: len(v) for s, v in stamps.items()}}
    return Recording(name=pcap.name, stamps=stamps, steer=values, read=read, info=info, steer_clipped=clipped)
