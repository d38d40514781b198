"""What every importer shares: camera frames, steering normalisation, splits, writing, report.

An importer turns each recording (one bag, one pcap session) into a :class:`Recording`:
per stream the message times, the normalised steering values, and a ``read`` function
that converts only the messages the 5 Hz synchronisation keeps. :func:`import_recordings`
then synchronises, splits, writes the dataset with :class:`DatasetWriter` (so
``data validate`` accepts it) and reports what was kept and dropped.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmx_bench import sensors
from mmx_bench.data.bins import STEER_BINS, bin_counts
from mmx_bench.data.format import DatasetError, DatasetWriter, open_dataset
from mmx_bench.data.importers.sync import RATE_HZ, SyncResult, synchronise

CAMS = sensors.CAM_NAMES  # stream names of the three cameras, in dataset order


class InputError(DatasetError):
    """An input fault: one line naming the file and the topic or field."""


# --- cameras --------------------------------------------------------------------------
def resize_rgb(rgb: np.ndarray) -> np.ndarray:
    """``uint8 [H, W, 3]`` -> ``uint8 [3, 120, 192]``: the paper scales 1920 x 1208 to 192 x 120.
    Area averaging (PIL's box filter) when shrinking, as cv2.INTER_AREA; bilinear when enlarging."""
    from PIL import Image

    h, w = rgb.shape[:2]
    if (h, w) != (sensors.CAM_H, sensors.CAM_W):
        shrink = h >= sensors.CAM_H and w >= sensors.CAM_W
        img = Image.fromarray(np.ascontiguousarray(rgb))
        img = img.resize((sensors.CAM_W, sensors.CAM_H),
                         Image.Resampling.BOX if shrink else Image.Resampling.BILINEAR)
        rgb = np.asarray(img)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def decode_compressed(data: bytes, where: str) -> np.ndarray:
    """JPEG/PNG bytes -> ``uint8 [H, W, 3]`` RGB."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img.convert("RGB"))
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(f"{where}: not a decodable image ({e})") from None


# --- steering ---------------------------------------------------------------------------
@dataclass
class SteerSpec:
    """Raw steering value -> [-1, 1] with the paper's sign (+1 = right).

    ``lo .. hi`` maps linearly onto -1 .. +1 (values outside are clipped and counted),
    then ``sign`` applies: ROS messages are positive-left, so the default -1 flips them.
    ``deadband`` sets |y| < deadband to exactly 0 (the paper's "straight" bin is y = 0).
    """
    lo: float = -1.0
    hi: float = 1.0
    sign: float = -1.0
    deadband: float = 0.0

    def __post_init__(self) -> None:
        if not self.hi > self.lo:
            raise ValueError(f"--steer-range {self.lo} {self.hi}: expected MIN < MAX")
        if self.sign not in (-1.0, 1.0):
            raise ValueError(f"--steer-sign {self.sign}: expected +1 or -1")

    def normalise(self, raw: np.ndarray) -> tuple[np.ndarray, int]:
        """Normalised float32 values and how many were clipped."""
        raw = np.asarray(raw, dtype=np.float64)
        y = 2.0 * (raw - self.lo) / (self.hi - self.lo) - 1.0
        y = np.where(np.abs(y) < 1e-12, 0.0, y)  # symmetric range: straight is exactly 0
        clipped = int(((y < -1.0 - 1e-9) | (y > 1.0 + 1e-9)).sum())
        y = self.sign * np.clip(y, -1.0, 1.0)
        y = np.where(np.abs(y) < self.deadband, 0.0, y)
        return (y + 0.0).astype(np.float32), clipped  # + 0.0: no -0.0 on disk


# --- recordings and splits ------------------------------------------------------------
# read(picks) yields (stream, index, array) for exactly the picked indices of the camera
# and LiDAR streams, in any order: cameras uint8 [3, 120, 192], LiDAR float32 [2, 16, 450].
Reader = Callable[[dict[str, np.ndarray]], Iterator[tuple[str, int, np.ndarray]]]


@dataclass
class Recording:
    name: str  # the file's name (no host paths in the manifest)
    stamps: dict[str, np.ndarray]  # stream -> message times (s)
    steer: np.ndarray  # [n steer messages] normalised
    read: Reader
    info: dict = field(default_factory=dict)  # importer-specific facts for the manifest
    steer_clipped: int = 0


@dataclass
class SplitSpec:
    """By recording (``val`` / ``test`` name recordings; the rest train) or, when neither is
    given, by time: each recording's first ``train`` fraction trains, the next ``val``
    fraction validates, the rest tests (contiguous time ranges, so nearby frames stay together)."""
    val: Sequence[str] = ()
    test: Sequence[str] = ()
    train_frac: float = 0.7
    val_frac: float = 0.15

    @property
    def by_recording(self) -> bool:
        return bool(self.val or self.test)

    def assign(self, rec: Recording, ticks: np.ndarray, span: tuple[float, float]) -> np.ndarray:
        """Split name per kept frame."""
        if self.by_recording:
            name = "val" if _matches(rec.name, self.val) else "test" if _matches(rec.name, self.test) else "train"
            return np.full(len(ticks), name, dtype=object)
        if not (0 < self.train_frac and 0 <= self.val_frac and self.train_frac + self.val_frac < 1):
            raise ValueError(f"--time-split {self.train_frac} {self.val_frac}: expected TRAIN > 0, VAL >= 0, "
                             f"TRAIN + VAL < 1 (the rest is test)")
        t0, t1 = span
        u = (ticks - t0) / max(t1 - t0, 1e-9)
        return np.where(u < self.train_frac, "train", np.where(u < self.train_frac + self.val_frac, "val", "test"))


def _matches(name: str, names: Sequence[str]) -> bool:
    return any(name == Path(n).name for n in names)


# --- the pipeline ------------------------------------------------------------------------
@dataclass
class Report:
    out: Path
    recordings: list[dict]
    sizes: dict[str, int]
    bins: dict[str, list[int]]
    figures: list[Path] = field(default_factory=list)

    def lines(self) -> list[str]:
        kept = sum(r["frames_kept"] for r in self.recordings)
        ticks = sum(r["ticks"] for r in self.recordings)
        out = [f"imported {kept} frames of {ticks} 5 Hz ticks into {self.out} "
               f"({', '.join(f'{s} {n}' for s, n in self.sizes.items())})"]
        for r in self.recordings:
            why = ", ".join(f"no {s} within tolerance: {n}" for s, n in r["dropped_missing"].items()) or "-"
            out.append(f"  {r['name']}: kept {r['frames_kept']}, dropped {r['frames_dropped']} ({why}); "
                       f"splits {r['splits']}; steering values clipped {r['steer_clipped']}")
        labels = [b.label for b in STEER_BINS]
        for split, counts in self.bins.items():
            out.append(f"  {split} steering bins: " + "  ".join(f"{lab} {c}" for lab, c in zip(labels, counts,
                                                                                           strict=True)))
            empty = [lab for lab, c in zip(labels, counts, strict=True) if c == 0]
            if empty and split == "train":
                out.append(f"  warning: train bins {empty} are empty (balanced sampling will skip them)")
        out += [f"  figure: {p}" for p in self.figures]
        return out


def import_recordings(recs: Sequence[Recording], out: str | Path, splits: SplitSpec, geometry: dict,
                      source: dict, rate_hz: float = RATE_HZ, tolerance_s: float = 0.06,
                      overwrite: bool = False, figures: bool = True) -> Report:
    """Synchronise, split and write ``recs`` as one dataset at ``out``; return the report."""
    # every check (names, sync, split sizes) runs before the long pass 2 in _write
    _check_names([r.name for r in recs], splits)
    synced = [_synchronise(rec, splits, rate_hz, tolerance_s) for rec in recs]
    sizes = _split_sizes(synced, out)
    path, per_rec = _write(synced, out, sizes, geometry, source, overwrite)

    ds = open_dataset(path)
    report = Report(path, per_rec, sizes, {s: bin_counts(np.asarray(ds.split(s).steer)).tolist() for s in sizes})
    if figures:
        from mmx_bench.data.show import histogram, montage

        fig = path / "figures"
        report.figures = [montage(ds, "test", fig / "montage_test.png"), histogram(ds, fig / "steering_histogram.png")]
    return report


@dataclass
class _Synced:
    """One recording after synchronisation: which messages each kept frame uses, and its split."""
    rec: Recording
    res: SyncResult
    assign: np.ndarray  # split name per kept frame


def _check_names(names: list[str], splits: SplitSpec) -> None:
    """Refuse two recordings with one file name, and a --val-bag/--test-bag that names no input."""
    if len(set(names)) != len(names):
        raise ValueError(f"recordings {names}: two share a file name (split and map ids go by name)")
    for n in (*splits.val, *splits.test):
        if not _matches(Path(n).name, names):
            raise ValueError(f"--val-bag/--test-bag {n}: not one of the inputs {names}")


def _synchronise(rec: Recording, splits: SplitSpec, rate_hz: float, tolerance_s: float) -> _Synced:
    """Synchronise one recording to the tick grid and assign each kept frame a split."""
    try:
        res = synchronise(rec.stamps, rate_hz, tolerance_s)
    except ValueError as e:
        raise InputError(f"{rec.name}: {e}") from None
    span = (float(res.ticks[0]), float(res.ticks[-1])) if res.n_kept else (0.0, 1.0)
    return _Synced(rec, res, splits.assign(rec, res.ticks, span))


def _split_sizes(synced: list[_Synced], out: str | Path) -> dict[str, int]:
    """Frames per split over all recordings; refuse a split that would be empty."""
    sizes = {s: int(sum((sy.assign == s).sum() for sy in synced)) for s in ("train", "val", "test")}
    empty = [s for s, n in sizes.items() if n == 0]
    if empty:
        raise InputError(f"{out}: split(s) {empty} would be empty ({sizes}); name recordings with "
                           f"--val-bag/--test-bag or adjust --time-split (or the sync --tolerance)")
    return sizes


def _write(synced: list[_Synced], out: str | Path, sizes: dict[str, int], geometry: dict, source: dict,
           overwrite: bool) -> tuple[Path, list[dict]]:
    """Write every recording into one dataset (atomically, see DatasetWriter); its path and per-recording facts."""
    per_rec = []
    offsets = dict.fromkeys(sizes, 0)
    with DatasetWriter(out, sizes, geometry, {"source": source}, overwrite=overwrite) as w:
        arrays = {s: {f: w.array(s, f) for f in ("cams", "lidar", "steer", "map_id", "pose", "time")} for s in sizes}
        for map_id, sy in enumerate(synced):
            rows = _write_labels(arrays, offsets, sy, map_id)
            _write_sensors(arrays, sy, rows)
            per_rec.append(_summary(sy, map_id, sizes))
        for a in arrays.values():
            for mm in a.values():
                mm.flush()
        del arrays, a  # drop the memory maps before finish() hashes and renames their folder
        w.extra["source"] = {**source, "recordings": per_rec}  # counts known only now
        path = w.finish()
    return path, per_rec


def _write_labels(arrays: dict[str, dict[str, np.ndarray]], offsets: dict[str, int], sy: _Synced,
                  map_id: int) -> np.ndarray:
    """Write one recording's steer, map id, pose and time; return each kept frame's row (advances ``offsets``)."""
    rec, res = sy.rec, sy.res
    # where each kept frame goes: (split, row)
    rows = np.empty(res.n_kept, dtype=np.int64)
    for s, a in arrays.items():
        sel = np.flatnonzero(sy.assign == s)
        rows[sel] = offsets[s] + np.arange(len(sel))
        a["steer"][rows[sel]] = rec.steer[res.picks["steer"][sel]]
        a["map_id"][rows[sel]] = map_id
        a["pose"][rows[sel]] = 0.0  # unknown for a real recording
        a["time"][rows[sel]] = res.ticks[sel]
        offsets[s] += len(sel)
    return rows


def _write_sensors(arrays: dict[str, dict[str, np.ndarray]], sy: _Synced, rows: np.ndarray) -> None:
    """Read (pass 2) and write one recording's kept camera and LiDAR messages into their rows."""
    rec, res = sy.rec, sy.res
    # message index -> kept frame, per stream (unique: see sync.py)
    where = {st: dict(zip(res.picks[st].tolist(), range(res.n_kept), strict=True)) for st in (*CAMS, "lidar")}
    seen = 0
    for stream, idx, arr in rec.read({st: res.picks[st] for st in (*CAMS, "lidar")}):
        k = where[stream][idx]
        a = arrays[sy.assign[k]]
        if stream == "lidar":
            a["lidar"][rows[k]] = arr
        else:
            a["cams"][rows[k], CAMS.index(stream)] = arr
        seen += 1
    if seen != 4 * res.n_kept:
        raise InputError(f"{rec.name}: read {seen} of {4 * res.n_kept} sensor messages (file changed?)")


def _summary(sy: _Synced, map_id: int, sizes: dict[str, int]) -> dict:
    """One recording's entry in the manifest and the report: what was kept, dropped and clipped."""
    rec, res, assign = sy.rec, sy.res, sy.assign
    return {"name": rec.name, "map_id": map_id, "ticks": res.n_ticks, "frames_kept": res.n_kept,
            "frames_dropped": res.n_dropped, "dropped_missing": dict(sorted(res.missing.items())),
            "splits": {s: int((assign == s).sum()) for s in sizes if (assign == s).any()},
            "steer_clipped": rec.steer_clipped, **rec.info}
