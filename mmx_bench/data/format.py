"""The suite's on-disk dataset format (docs/design.md sections 1 and 8).

A dataset is a folder::

    manifest.json          format, format_version, geometry (max_range_m, ...), splits, fingerprint
    <split>/<field>.npy    one .npy per field, loaded memory-mapped

with splits ``train``, ``val``, ``test`` and per split the fields of :data:`FIELDS`.
The manifest records each file's shape, dtype and SHA-256; the fingerprint is the
SHA-256 of the canonical JSON of the format version, geometry and those hashes,
so it names the content, whoever wrote it (the simulator, an importer). Nothing
time- or host-dependent goes in the manifest: same content, same bytes.

Writing is atomic: everything goes into a temporary folder next to the target,
which is renamed into place only once complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmx_bench import sensors
from mmx_bench.io import atomic_write_bytes

FORMAT = "mmx-bench-dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
# field -> (dtype, per-sample shape)
FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "cams": (np.dtype(np.uint8), sensors.CAMS_SHAPE),
    "lidar": (np.dtype(np.float16), sensors.LIDAR_SHAPE),
    "steer": (np.dtype(np.float32), ()),
    "map_id": (np.dtype(np.int32), ()),
    "pose": (np.dtype(np.float32), (3,)),
    "time": (np.dtype(np.float64), ()),
}
MANIFEST = "manifest.json"


class DatasetError(ValueError):
    """A dataset fault; the message is one line naming the file and the field."""


# --- reading -------------------------------------------------------------------------
@dataclass
class Split:
    name: str
    cams: np.ndarray  # [N, 3, 3, 120, 192] uint8, memory-mapped
    lidar: np.ndarray  # [N, 2, 16, 450] float16
    steer: np.ndarray  # [N] float32
    map_id: np.ndarray  # [N] int32
    pose: np.ndarray  # [N, 3] float32 (x, y, yaw)
    time: np.ndarray  # [N] float64

    def __len__(self) -> int:
        return len(self.steer)


@dataclass
class Dataset:
    path: Path
    manifest: dict

    @property
    def fingerprint(self) -> str:
        return self.manifest["fingerprint"]

    @property
    def max_range_m(self) -> float:
        return float(self.manifest["geometry"]["max_range_m"])

    @property
    def splits(self) -> list[str]:
        return list(self.manifest["splits"])

    @property
    def frames(self) -> dict[str, int]:
        """Frames per split, as the manifest records them."""
        return {name: int(entry["n"]) for name, entry in self.manifest["splits"].items()}

    def split(self, name: str) -> Split:
        if name not in self.manifest["splits"]:
            raise DatasetError(f"{self.path / MANIFEST}: no split {name!r} (has {self.splits})")
        arrays = {f: _load(self.path, name, f, self.manifest["splits"][name]) for f in FIELDS}
        return Split(name=name, **arrays)


def _load(root: Path, split: str, field: str, entry: dict) -> np.ndarray:
    rel = f"{split}/{field}.npy"
    path = root / rel
    if not path.is_file():
        raise DatasetError(f"{path}: missing file (split {split!r}, field {field!r})")
    try:
        arr = np.load(path, mmap_mode="r")
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"{path}: not a readable .npy file (field {field!r}: {str(e).splitlines()[0]})") from None
    dtype, shape = FIELDS[field]
    n = entry["n"]
    if arr.dtype != dtype:
        raise DatasetError(f"{path}: field {field!r} has dtype {arr.dtype}, expected {dtype}")
    if arr.shape != (n, *shape):
        raise DatasetError(f"{path}: field {field!r} has shape {list(arr.shape)}, expected {[n, *shape]}")
    recorded = entry["files"][field].get("shape")
    if recorded is not None and list(recorded) != list(arr.shape):
        raise DatasetError(f"{root / MANIFEST}: field 'splits.{split}.files.{field}.shape' is {recorded}, the file "
                           f"{rel} has {list(arr.shape)}")
    return arr


def _read_manifest(root: Path) -> dict:
    root = Path(root)
    if root.is_file():
        raise DatasetError(f"{root}: is a file, expected a dataset folder (with a manifest.json)")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a dataset folder (no such directory)")
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise DatasetError(f"{mpath}: missing file (every dataset folder has a manifest.json)")
    try:
        m = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{mpath}: not valid JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise DatasetError(f"{mpath}: field 'format' is {m.get('format') if isinstance(m, dict) else m!r}, "
                           f"expected {FORMAT!r}")
    if m.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{mpath}: field 'format_version' is {m.get('format_version')!r}, unknown to this "
                           f"mmx-bench (it reads version {FORMAT_VERSION})")
    for key, tp in (("geometry", dict), ("splits", dict), ("fingerprint", str)):
        if not isinstance(m.get(key), tp):
            raise DatasetError(f"{mpath}: field {key!r} is missing or not a {tp.__name__}")
    mr = m["geometry"].get("max_range_m")
    if not isinstance(mr, int | float) or isinstance(mr, bool) or not mr > 0:
        raise DatasetError(f"{mpath}: field 'geometry.max_range_m' is {mr!r}, expected a positive number")
    for name, entry in m["splits"].items():
        if name not in SPLITS:
            raise DatasetError(f"{mpath}: field 'splits' has unknown split {name!r} (expected some of {SPLITS})")
        n = entry.get("n") if isinstance(entry, dict) else None
        if not isinstance(n, int) or n < 0 or not isinstance(entry.get("files"), dict):
            raise DatasetError(f"{mpath}: field 'splits.{name}' needs a count 'n' >= 0 and 'files'")
        for field in FIELDS:
            if not isinstance(entry["files"].get(field), dict) or "sha256" not in entry["files"][field]:
                raise DatasetError(f"{mpath}: field 'splits.{name}.files.{field}' is missing or has no sha256")
    return m


def open_dataset(path: str | Path) -> Dataset:
    """Open a dataset (manifest and array headers checked; contents not scanned)."""
    root = Path(path)
    ds = Dataset(root, _read_manifest(root))
    for name in ds.splits:
        ds.split(name)  # every file present with the right dtype and shape
    return ds


# --- hashes ------------------------------------------------------------------------------
def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def fingerprint_of(geometry: dict, splits: dict) -> str:
    core = {"format_version": FORMAT_VERSION, "geometry": geometry,
            "files": {s: {f: e["files"][f]["sha256"] for f in FIELDS} for s, e in sorted(splits.items())}}
    return hashlib.sha256(json.dumps(core, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


# --- writing ---------------------------------------------------------------------------------
def _check_geometry(geometry: dict) -> None:
    mr = geometry.get("max_range_m")
    if not isinstance(mr, int | float) or isinstance(mr, bool) or not mr > 0:
        raise DatasetError(f"geometry: field 'max_range_m' is {mr!r}, expected a positive number")


class DatasetWriter:
    """Allocates a dataset's arrays as writable memory maps in a temporary folder;
    :meth:`finish` hashes them, writes the manifest and renames the folder into place.

    Use as a context manager; on an exception the temporary folder is removed.
    """

    def __init__(self, out: str | Path, sizes: dict[str, int], geometry: dict, extra_manifest: dict | None = None,
                 overwrite: bool = False) -> None:
        self.out = Path(out).absolute()
        if self.out.exists() and not overwrite:
            raise DatasetError(f"{self.out}: already exists (pass overwrite=True / --overwrite to replace it)")
        for name in sizes:
            if name not in SPLITS:
                raise DatasetError(f"splits: unknown split {name!r} (expected some of {SPLITS})")
        _check_geometry(geometry)
        self.sizes, self.geometry, self.extra = dict(sizes), dict(geometry), dict(extra_manifest or {})
        self.tmp = self.out.parent / f".{self.out.name}.tmp-{uuid.uuid4().hex[:8]}"
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir()
        for name, n in self.sizes.items():
            (self.tmp / name).mkdir()
            for field, (dtype, shape) in FIELDS.items():
                np.lib.format.open_memmap(self.tmp / name / f"{field}.npy", mode="w+", dtype=dtype, shape=(n, *shape))

    def array(self, split: str, field: str) -> np.ndarray:
        """A writable memory map of one field (any process may open its own)."""
        return np.load(self.tmp / split / f"{field}.npy", mmap_mode="r+")

    def finish(self) -> Path:
        files = [(n, f) for n in self.sizes for f in FIELDS]
        with ThreadPoolExecutor(2) as pool:
            digests = list(pool.map(lambda nf: file_sha256(self.tmp / nf[0] / f"{nf[1]}.npy"), files))
        splits: dict = {n: {"n": int(k), "files": {}} for n, k in self.sizes.items()}
        for (name, field), digest in zip(files, digests, strict=True):
            dtype, shape = FIELDS[field]
            splits[name]["files"][field] = {"file": f"{name}/{field}.npy", "dtype": dtype.name,
                                            "shape": [self.sizes[name], *shape], "sha256": digest}
        manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "geometry": self.geometry,
                    "splits": splits, "fingerprint": fingerprint_of(self.geometry, splits), **self.extra}
        (self.tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        _swap_into_place(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is not None:
            self.abort()


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``; an existing ``out`` is moved aside first, then deleted,
    so ``out`` never names a half-written folder."""
    if out.exists():
        trash = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(out, trash)
        os.replace(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out)


def write_dataset(out: str | Path, splits: dict[str, dict[str, np.ndarray]], geometry: dict,
                  extra_manifest: dict | None = None, overwrite: bool = False) -> Path:
    """Write in-memory arrays as a dataset (the tests' small datasets; importers stream with
    :class:`DatasetWriter`); every field of :data:`FIELDS`
    is required per split, with the dtype-castable values and shapes given there."""
    sizes = {}
    for name, arrays in splits.items():
        missing = [f for f in FIELDS if f not in arrays]
        if missing:
            raise DatasetError(f"splits.{name}: missing field(s) {missing}")
        unknown = [f for f in arrays if f not in FIELDS]
        if unknown:
            raise DatasetError(f"splits.{name}: unknown field(s) {unknown} (expected {list(FIELDS)})")
        sizes[name] = len(arrays["steer"])
        for field, (_, shape) in FIELDS.items():
            if tuple(np.shape(arrays[field])) != (sizes[name], *shape):
                raise DatasetError(f"splits.{name}.{field}: shape {list(np.shape(arrays[field]))}, "
                                   f"expected {[sizes[name], *shape]}")
    with DatasetWriter(out, sizes, geometry, extra_manifest, overwrite) as w:
        for name, arrays in splits.items():
            for field, (dtype, _) in FIELDS.items():
                mm = w.array(name, field)
                mm[:] = np.asarray(arrays[field]).astype(dtype, copy=False)
                mm.flush()
                del mm
        return w.finish()
