"""Checking a dataset's contents against its manifest: ``mmx-bench data validate``, and the same check,
remembered, before training (so a run's fingerprint describes the bytes it trains on)."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from mmx_bench.data.format import FIELDS, MANIFEST, Dataset, DatasetError, file_sha256, fingerprint_of, open_dataset
from mmx_bench.io import atomic_write_bytes

_CHUNK = 1024  # samples per chunk when scanning values
# field -> (lo, hi) allowed value range (None: no range), checked with NaN/inf
_RANGES: dict[str, tuple[float, float] | None] = {
    "lidar": (0.0, 1.0), "steer": (-1.0, 1.0), "map_id": (0, np.iinfo(np.int32).max), "pose": None, "time": None,
}


def validate_dataset(path: str | Path) -> Dataset:
    """Check everything, raising :class:`DatasetError` on the first fault: files, dtypes,
    shapes, NaN/inf, value ranges, per-file hashes and the fingerprint."""
    ds = open_dataset(path)
    for name in ds.splits:
        sp = ds.split(name)
        for field, rng in _RANGES.items():
            arr, fpath = getattr(sp, field), ds.path / name / f"{field}.npy"
            for i in range(0, len(arr), _CHUNK):
                chunk = np.asarray(arr[i : i + _CHUNK])
                if chunk.dtype.kind == "f" and not np.isfinite(chunk).all():
                    j = i + int(np.flatnonzero(~np.isfinite(chunk.reshape(len(chunk), -1)).all(1))[0])
                    raise DatasetError(f"{fpath}: field {field!r} has NaN or inf (sample {j})")
                if rng is not None and len(chunk) and (chunk.min() < rng[0] or chunk.max() > rng[1]):
                    flat = chunk.reshape(len(chunk), -1)
                    j = i + int(np.flatnonzero(((flat < rng[0]) | (flat > rng[1])).any(1))[0])
                    raise DatasetError(f"{fpath}: field {field!r} has values outside [{rng[0]}, {rng[1]}] "
                                       f"(sample {j}: min {float(flat.min())}, max {float(flat.max())})")
    files = [(n, f) for n in ds.splits for f in FIELDS]
    with ThreadPoolExecutor(2) as pool:  # hashlib releases the GIL: both cores hash
        digests = list(pool.map(lambda nf: file_sha256(ds.path / nf[0] / f"{nf[1]}.npy"), files))
    for (name, field), digest in zip(files, digests, strict=True):
        if digest != ds.manifest["splits"][name]["files"][field]["sha256"]:
            raise DatasetError(f"{ds.path / name / f'{field}.npy'}: field {field!r} content hash differs from "
                               f"the manifest (the file changed after it was written)")
    expected = fingerprint_of(ds.manifest["geometry"], ds.manifest["splits"])
    if ds.fingerprint != expected:
        raise DatasetError(f"{ds.path / MANIFEST}: field 'fingerprint' is {ds.fingerprint[:12]}..., "
                           f"the content gives {expected[:12]}...")
    return ds


def verified_dataset(path: str | Path, cache_dir: Path) -> Dataset:
    """:func:`validate_dataset`, remembered: a dataset whose manifest and files have the size and
    modification time they had when it last passed is not scanned again (``cache_dir`` holds one small
    file per fingerprint). Training calls this before it starts, so a run's fingerprint describes the
    bytes it trains on."""
    ds = open_dataset(path)
    files = [ds.path / MANIFEST] + [ds.path / n / f"{f}.npy" for n in ds.splits for f in FIELDS]
    stamp = [[str(f), f.stat().st_size, f.stat().st_mtime_ns] for f in files]
    mark = Path(cache_dir) / f"{ds.fingerprint}.json"
    try:
        if json.loads(mark.read_text()) == stamp:
            return ds
    except (OSError, ValueError):
        pass
    ds = validate_dataset(path)
    atomic_write_bytes(mark, json.dumps(stamp).encode())
    return ds
