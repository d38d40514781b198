"""ROS1 ``.bag`` and ROS2 (sqlite3 ``.db3`` / ``.mcap``, or their folder) recordings -> a dataset.

Read with the pure-Python ``rosbags`` library (no ROS install). Cameras are
``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``, the LiDAR is
``sensor_msgs/PointCloud2``, the steering command is one numeric field of any
message (``std_msgs/Float32`` ``data``, ``ackermann_msgs/AckermannDriveStamped``
``drive.steering_angle``, ``sensor_msgs/Joy`` ``axes[N]``, ...).

Each bag is read twice: first every message's time (and the steering values) for the
5 Hz synchronisation, then only the camera and LiDAR messages it keeps, converted as
the paper does (section IV-B, see common.py and depthmap.py).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mmx_bench.data.importers import depthmap
from mmx_bench.data.importers.common import CAMS, InputError, Recording, SteerSpec, decode_compressed, resize_rgb

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

    from mmx_bench.data.importers.common import Reader

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CLOUD = "sensor_msgs/msg/PointCloud2"
# steering message type -> (default field, whether its values are already in [-1, 1])
STEER_TYPES = {
    "std_msgs/msg/Float32": ("data", True),
    "std_msgs/msg/Float64": ("data", True),
    "sensor_msgs/msg/Joy": (None, True),  # which axis is the user's: --steer-field axes[N]
    "ackermann_msgs/msg/AckermannDriveStamped": ("drive.steering_angle", False),
    "ackermann_msgs/msg/AckermannDrive": ("steering_angle", False),
    "geometry_msgs/msg/Twist": ("angular.z", False),
    "geometry_msgs/msg/TwistStamped": ("twist.angular.z", False),
}
INTENSITY_FIELDS = ("intensity", "reflectivity")  # VLP-16 drivers say intensity; Ouster has both
# PointField datatype -> numpy type
_PF = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@dataclass
class BagOptions:
    camera_topics: Sequence[str]  # left, center, right
    lidar_topic: str
    steer_topic: str
    steer: SteerSpec
    steer_field: str | None = None  # None: the message type's default
    steer_range_given: bool = False  # physical units (radians, rad/s) need --steer-range
    max_range_m: float = 100.0
    ring_order: str = "auto"  # see depthmap.RING_ORDERS
    intensity_field: str | None = None  # None: intensity, else reflectivity
    stamps: str = "header"  # header: message header stamps where present; bag: record time

    def topics(self) -> dict[str, str]:
        if len(self.camera_topics) != 3:
            raise ValueError(f"--camera-topics: expected 3 topics (left center right), got {len(self.camera_topics)}")
        topics = dict(zip(CAMS, self.camera_topics, strict=True)) | {"lidar": self.lidar_topic,
                                                                      "steer": self.steer_topic}
        dup = {t for t in topics.values() if list(topics.values()).count(t) > 1}
        if dup:
            raise ValueError(f"topic(s) {sorted(dup)} given for two sensors")
        return topics


# --- messages -> arrays -------------------------------------------------------------------
def image_rgb(msg: object, where: str) -> np.ndarray:
    """A ``sensor_msgs/Image`` or ``CompressedImage`` as ``uint8 [H, W, 3]`` RGB."""
    if hasattr(msg, "format"):  # CompressedImage
        return decode_compressed(bytes(msg.data), where)
    enc = msg.encoding.lower()
    chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
    if chans is None:
        raise InputError(f"{where}: image encoding {msg.encoding!r} not supported "
                         f"(rgb8, bgr8, rgba8, bgra8, mono8)")
    h, w = int(msg.height), int(msg.width)
    data = np.asarray(msg.data, dtype=np.uint8)
    if int(msg.step) < w * chans or len(data) < h * int(msg.step):
        raise InputError(f"{where}: image data of {len(data)} bytes does not fit {h} x {w} {msg.encoding} "
                         f"(step {msg.step})")
    img = data[: h * msg.step].reshape(h, msg.step)[:, : w * chans].reshape(h, w, chans)
    if chans == 1:
        return np.repeat(img, 3, axis=2)
    if enc.startswith("bgr"):
        img = img[..., 2::-1]  # BGR(A) -> RGB
    return img[..., :3]


def cloud_arrays(msg: object, where: str, intensity_field: str | None) -> dict[str, np.ndarray]:
    """A ``sensor_msgs/PointCloud2`` as ``xyz [N, 3]``, ``intensity [N]`` and ``ring [N]`` (when
    the cloud has one); points with non-finite coordinates are dropped (organised clouds)."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise InputError(f"{where}: PointCloud2 has no field(s) {missing} (fields: {', '.join(fields)})")
    if intensity_field is not None:
        ifield = intensity_field if intensity_field in fields else None
    else:
        ifield = next((n for n in INTENSITY_FIELDS if n in fields), None)
    if ifield is None:
        raise InputError(f"{where}: PointCloud2 has no {intensity_field or 'intensity/reflectivity'} field "
                         f"(fields: {', '.join(fields)}); the depth map needs reflectivity "
                         f"(--intensity-field NAME picks another)")
    names = ["x", "y", "z", ifield] + (["ring"] if "ring" in fields else [])
    endian = ">" if msg.is_bigendian else "<"
    for n in names:
        if fields[n].datatype not in _PF:
            raise InputError(f"{where}: PointCloud2 field {n!r} has unknown datatype {fields[n].datatype}")
    dtype = np.dtype({"names": names, "formats": [endian + _PF[fields[n].datatype] for n in names],
                      "offsets": [fields[n].offset for n in names], "itemsize": int(msg.point_step)})
    h, w, step = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if len(data) < h * step or step < w * msg.point_step:
        raise InputError(f"{where}: PointCloud2 data of {len(data)} bytes does not fit {h} x {w} points "
                         f"(row_step {step}, point_step {msg.point_step})")
    pts = np.ascontiguousarray(data[: h * step].reshape(h, step)[:, : w * msg.point_step]).view(dtype).reshape(-1)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    ok = np.isfinite(xyz).all(axis=1)
    out = {"xyz": xyz[ok], "intensity": pts[ifield][ok].astype(np.float64)}
    if "ring" in fields:
        out["ring"] = pts["ring"][ok].astype(np.int64)
    return out


def cloud_depth_map(cloud: dict[str, np.ndarray], ring_order: str | None, max_range_m: float) -> np.ndarray:
    rows = (depthmap.rows_from_ring(cloud["ring"], ring_order) if ring_order and "ring" in cloud
            else depthmap.rows_from_elevation(cloud["xyz"]))
    return depthmap.depth_map(cloud["xyz"], cloud["intensity"], rows, max_range_m)


_PART = re.compile(r"^([A-Za-z_]\w*)(?:\[(-?\d+)\])?$")


def field_value(msg: object, path: str, where: str) -> float:
    """``msg``'s numeric field at ``path`` (``data``, ``drive.steering_angle``, ``axes[2]``)."""
    obj = msg
    for part in path.split("."):
        m = _PART.match(part)
        if not m or not hasattr(obj, m.group(1)):
            fields = [f for f in getattr(obj, "__dataclass_fields__", {}) if not f.startswith("_")]
            raise InputError(f"{where}: no field {path!r} (at {part!r}; fields there: {', '.join(fields)})")
        obj = getattr(obj, m.group(1))
        if m.group(2) is not None:
            try:
                obj = obj[int(m.group(2))]
            except (IndexError, TypeError):
                raise InputError(f"{where}: field {path!r}: index {m.group(2)} out of range "
                                 f"(length {len(obj) if hasattr(obj, '__len__') else '?'})") from None
    try:
        return float(obj)
    except (TypeError, ValueError):
        raise InputError(f"{where}: field {path!r} is not a number ({type(obj).__name__})") from None


def _stamp(msg: object, bag_ns: int, mode: str) -> float:
    header = getattr(msg, "header", None)
    if mode == "header" and header is not None:
        t = header.stamp.sec + header.stamp.nanosec * 1e-9
        if t > 0:
            return t
    return bag_ns * 1e-9


# --- one bag -------------------------------------------------------------------------------
def _open(path: Path) -> AnyReader:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise InputError(f"{path}: no such bag")
    # ROS1 bags carry their message definitions; old ROS2 bags may not: assume Humble's
    try:  # the constructor already reads a ROS2 bag's metadata (an empty folder fails there)
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # rosbags raises several reader errors; all mean "not a readable bag"
        raise InputError(f"{path}: not a readable ROS1/ROS2 bag ({str(e).splitlines()[0]})") from None
    return reader


def read_bag(path: str | Path, opt: BagOptions) -> Recording:
    """Index one bag (pass 1) and return its :class:`Recording`, whose ``read`` does pass 2."""
    path = Path(path)
    topics = opt.topics()
    stream_of = {t: s for s, t in topics.items()}
    with closing(_open(path)) as reader:
        if reader.message_count == 0:
            raise InputError(f"{path}: empty bag (no messages)")
        by_topic = _connections(reader, path, topics)
        steer_type, steer_field, where_s = _steer_source(path, opt, by_topic[opt.steer_topic])
        stamps, raw_steer, ring_order = _index(reader, path, opt, topics, stream_of, by_topic, steer_field, where_s)
    steer, clipped = opt.steer.normalise(np.array(raw_steer))
    info = {"topics": dict(topics), "steer_type": steer_type, "steer_field": steer_field,
            "ring_order": ring_order or "elevation", "messages": {s: len(v) for s, v in stamps.items()}}
    return Recording(name=path.name, stamps={s: np.array(v) for s, v in stamps.items()}, steer=steer,
                     read=_sensor_reader(path, opt, topics, stream_of, ring_order), info=info, steer_clipped=clipped)


def _connections(reader: AnyReader, path: Path, topics: dict[str, str]) -> dict[str, list[Connection]]:
    """Topic -> its connections; refuse a topic the bag lacks or one of the wrong message type."""
    by_topic = {}
    for stream, topic in topics.items():
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise InputError(f"{path}: topic {topic} ({stream}) not found (topics: {', '.join(sorted(reader.topics))})")
        types = {c.msgtype for c in conns}
        allowed = ({IMAGE, COMPRESSED} if stream in CAMS else {CLOUD} if stream == "lidar" else None)
        if allowed is not None and not types <= allowed:
            raise InputError(f"{path}: topic {topic} ({stream}) has type {', '.join(sorted(types))}, "
                             f"expected {' or '.join(sorted(allowed))}")
        by_topic[topic] = conns
    return by_topic


def _steer_source(path: Path, opt: BagOptions, conns: list[Connection]) -> tuple[str, str, str]:
    """The steering message type, field and error prefix; refuse a missing field, or raw units without --steer-range."""
    steer_type = next(iter({c.msgtype for c in conns}))
    default_field, unit_range = STEER_TYPES.get(steer_type, (None, False))
    steer_field = opt.steer_field or default_field
    where_s = f"{path}: topic {opt.steer_topic} ({steer_type})"
    if steer_field is None:
        raise InputError(f"{where_s}: pass --steer-field (e.g. axes[0] for a Joy message, or a dotted field path)")
    if not unit_range and not opt.steer_range_given:
        raise InputError(f"{where_s}: field {steer_field} is in physical units; pass --steer-range MIN MAX "
                         f"(the values that mean full left / full right before the sign flip)")
    return steer_type, steer_field, where_s


def _index(reader: AnyReader, path: Path, opt: BagOptions, topics: dict[str, str], stream_of: dict[str, str],
           by_topic: dict[str, list[Connection]], steer_field: str, where_s: str,
           ) -> tuple[dict[str, list[float]], list[float], str | None]:
    """Pass 1: every message's time per stream, the raw steering values, and the bag's ring order."""
    stamps: dict[str, list[float]] = {s: [] for s in topics}
    raw_steer: list[float] = []
    ring_order, first_cloud = None, True
    conns = [c for cs in by_topic.values() for c in cs]
    for conn, ns, raw in reader.messages(connections=conns):
        stream = stream_of[conn.topic]
        msg = reader.deserialize(raw, conn.msgtype)
        stamps[stream].append(_stamp(msg, ns, opt.stamps))
        if stream == "steer":
            raw_steer.append(field_value(msg, steer_field, where_s))
        elif stream == "lidar" and first_cloud:
            # check the fields now, not after a long pass; pick the ring order once per bag
            cloud = cloud_arrays(msg, f"{path}: topic {conn.topic}", opt.intensity_field)
            ring_order = _ring_order(cloud, opt.ring_order, f"{path}: topic {conn.topic}")
            first_cloud = False
    for stream, topic in topics.items():
        if not stamps[stream]:
            raise InputError(f"{path}: topic {topic} ({stream}) has no messages")
    return stamps, raw_steer, ring_order


def _sensor_reader(path: Path, opt: BagOptions, topics: dict[str, str], stream_of: dict[str, str],
                   ring_order: str | None) -> Reader:
    """Pass 2 as a :data:`Reader`: reopen the bag and convert only the picked camera and LiDAR messages."""
    def read(picks: dict[str, np.ndarray]) -> Iterator[tuple[str, int, np.ndarray]]:
        wanted = {s: set(v.tolist()) for s, v in picks.items()}
        count = dict.fromkeys(topics, 0)
        sensor_topics = {topics[s] for s in (*CAMS, "lidar")}
        with closing(_open(path)) as r:  # connections belong to their reader: take this one's
            sensor_conns = [c for c in r.connections if c.topic in sensor_topics]
            for conn, _, raw in r.messages(connections=sensor_conns):
                stream = stream_of[conn.topic]
                i = count[stream]
                count[stream] += 1
                if i not in wanted[stream]:
                    continue  # a redundant frame
                msg = r.deserialize(raw, conn.msgtype)
                where = f"{path}: topic {conn.topic}"
                if stream == "lidar":
                    cloud = cloud_arrays(msg, where, opt.intensity_field)
                    yield stream, i, cloud_depth_map(cloud, ring_order, opt.max_range_m)
                else:
                    yield stream, i, resize_rgb(image_rgb(msg, where))

    return read


def _ring_order(cloud: dict[str, np.ndarray], wanted: str, where: str) -> str | None:
    """The ring order to use for this bag, or None for rows from elevation."""
    if "ring" not in cloud:
        return None
    if wanted != "auto":
        return wanted
    order = depthmap.detect_ring_order(cloud["xyz"], cloud["ring"])
    if order is None:
        warnings.warn(f"{where}: the ring field matches no known ring order; rows come from elevation",
                      stacklevel=2)
    return order
