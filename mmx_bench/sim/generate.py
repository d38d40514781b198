"""Simulate a whole dataset: maps per split, the expert's drive, both sensors, on disk.

Work is cut into chunks of at most :data:`CHUNK` frames of one map. A work item is
one map's chunks: it builds the map and drives it once (deterministic from the map's
seed) and renders each chunk with the chunk's own seed, so the bytes depend on (cfg,
chunk layout) only, never on the number of workers. Items go out largest first so
both workers stay busy to the end. Workers write straight into the output's .npy
files; the writer hashes and renames the folder into place when all items are done.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mmx_bench import sensors
from mmx_bench.config import DataConfig
from mmx_bench.data.format import SPLITS, DatasetError, DatasetWriter, open_dataset
from mmx_bench.sim.driver import Drive, drive
from mmx_bench.sim.render import Renderer, geometry
from mmx_bench.sim.textures import make_style
from mmx_bench.sim.truck import draw_pace
from mmx_bench.sim.world import World, make_world

SIM_VERSION = 5  # bump when the simulator's output changes for the same config
CHUNK = 128  # frames per work item
_SPLIT_CODE = {"train": 1, "val": 2, "test": 3}


@dataclass(frozen=True)
class Chunk:
    split: str
    map_index: int  # within the split
    map_id: int  # global: train maps first, then val, then test
    map_frames: int  # frames of the whole map
    first: int  # first frame of this chunk within the map
    n: int
    offset: int  # row of the chunk's first frame in the split's arrays


def split_sizes(cfg: DataConfig) -> dict[str, tuple[int, int]]:
    """(frames, maps) per split, refusing impossible configs with a clear message."""
    out = {}
    for s in SPLITS:
        n, m = getattr(cfg, s), getattr(cfg, f"maps_{s}")
        if n < 0 or m < 1 or (n > 0 and m > n):
            raise ValueError(f"data.{s}={n}, data.maps_{s}={m}: expected frames >= 0 and 1 <= maps <= frames")
        out[s] = (n, m)
    return out


def plan(cfg: DataConfig) -> list[Chunk]:
    chunks, map_id = [], 0
    for s, (n, m) in split_sizes(cfg).items():
        per_map = [n // m + (1 if i < n % m else 0) for i in range(m)]
        offset = 0
        for i, k in enumerate(per_map):
            for first in range(0, k, CHUNK):
                chunks.append(Chunk(s, i, map_id, k, first, min(CHUNK, k - first), offset + first))
            offset += k
            map_id += 1
    return chunks


def _seed(cfg: DataConfig, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([cfg.seed, *keys]))


def route_length(frames: int) -> float:
    """Enough route for ``frames`` at 0.2 m per frame (episodes overlap), within 40-250 m."""
    return float(np.clip(frames * 0.2, 40.0, 250.0))


def _map_world(cfg: DataConfig, split: str, map_index: int, map_frames: int) -> World:
    """The map of (split, map_index) in the dataset's one building style."""
    key = (_SPLIT_CODE[split], map_index)
    return make_world(_seed(cfg, *key, 1), make_style(_seed(cfg, 0), cfg.sim), route_length(map_frames))


def _map_drive(cfg: DataConfig, split: str, map_index: int, map_frames: int, n_frames: int):
    """The map of (split, map_index) and the expert's first ``n_frames`` on it (a prefix of its whole
    drive): what rendering and ``steering_labels`` share."""
    world = _map_world(cfg, split, map_index, map_frames)
    return world, drive(world, n_frames, _seed(cfg, _SPLIT_CODE[split], map_index, 2), cfg.sim)


def split_maps(cfg: DataConfig, split: str) -> list[tuple[World, float]]:
    """The maps of ``split``, each with the operator's pace on it (m/s) as its recording drew it: what
    closed-loop driving (``mmx_bench.drive``) drives on."""
    maps = {c.map_index: c.map_frames for c in plan(cfg) if c.split == split}
    return [(_map_world(cfg, split, i, n), draw_pace(_seed(cfg, _SPLIT_CODE[split], i, 2))) for i, n in maps.items()]


def render_chunks(cfg: DataConfig, chunks: list[Chunk]) -> Iterator[tuple[Chunk, dict[str, np.ndarray]]]:
    """The arrays (every field of the format) of chunks of one map, in order."""
    ch = chunks[0]
    assert all((c.split, c.map_index) == (ch.split, ch.map_index) for c in chunks), "one map per call"
    key = (_SPLIT_CODE[ch.split], ch.map_index)
    world, rec = _map_drive(cfg, ch.split, ch.map_index, ch.map_frames, max(c.first + c.n for c in chunks))
    r = Renderer(world, _seed(cfg, *key, 3, ch.first), noise_std=cfg.sim.camera_noise,
                 blur_px=cfg.sim.camera_blur_px)  # the per-map work (textures, falloffs) once
    for i, ch in enumerate(chunks):
        if i:
            r.reseed(_seed(cfg, *key, 3, ch.first))  # each chunk its own noise, as if rendered alone
        yield ch, _render(r, rec, ch)


def steering_labels(cfg: DataConfig, split: str) -> np.ndarray:
    """The expert's labels of ``split``, exactly as :func:`render_chunks` drives them, without rendering."""
    return expert_drives(cfg, split)[0]


def expert_drives(cfg: DataConfig, split: str) -> tuple[np.ndarray, np.ndarray]:
    """The expert's labels of ``split`` and its demands (pure pursuit before the hand's habits), without
    rendering."""
    maps = {c.map_index: c.map_frames for c in plan(cfg) if c.split == split}
    drives = [_map_drive(cfg, split, i, n, n)[1] for i, n in maps.items()]
    if not drives:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    return np.concatenate([d.steer for d in drives]), np.concatenate([d.demand for d in drives])


def _render(r: Renderer, rec: Drive, ch: Chunk) -> dict[str, np.ndarray]:
    """Both sensors at the chunk's poses, and the rest of the format's fields."""
    poses = rec.pose[ch.first : ch.first + ch.n]
    cams = np.empty((ch.n, *sensors.CAMS_SHAPE), dtype=np.uint8)
    lidar = np.empty((ch.n, *sensors.LIDAR_SHAPE), dtype=np.float16)
    for i, p in enumerate(poses):
        cams[i], lidar[i] = r.frame(p)
    return {
        "cams": cams,
        "lidar": lidar,
        "steer": rec.steer[ch.first : ch.first + ch.n],
        "map_id": np.full(ch.n, ch.map_id, dtype=np.int32),
        "pose": poses.astype(np.float32),
        "time": rec.time[ch.first : ch.first + ch.n],
    }


def _work(args: tuple[DataConfig, list[Chunk], str]) -> int:
    cfg, chunks, tmp = args
    for ch, arrays in render_chunks(cfg, chunks):
        _write(Path(tmp), ch, arrays)
    return sum(ch.n for ch in chunks)


def _write(tmp: Path, ch: Chunk, arrays: dict[str, np.ndarray]) -> None:
    for field, value in arrays.items():
        # plain positioned writes into the .npy files: cheaper than faulting in and syncing a memory map
        with open(tmp / ch.split / f"{field}.npy", "r+b") as f:
            major, _ = np.lib.format.read_magic(f)
            shape, _, dtype = (np.lib.format.read_array_header_1_0 if major == 1 else
                               np.lib.format.read_array_header_2_0)(f)
            value = np.ascontiguousarray(value, dtype=dtype)
            assert value.shape[1:] == tuple(shape[1:]) and ch.offset + ch.n <= shape[0], (field, value.shape, shape)
            os.pwrite(f.fileno(), memoryview(value.reshape(-1)).cast("B"), f.tell() + ch.offset * value[0].nbytes)


def source_of(cfg: DataConfig) -> dict:
    return {"generator": "mmx_bench.sim", "sim_version": SIM_VERSION, "config": dataclasses.asdict(cfg)}


# float64 functions the simulator calls, by the NumPy dispatch signature of their loops
_MATH = {"sin": "dd", "cos": "dd", "exp": "dd", "log": "dd", "arctan2": "ddd"}


def numpy_math_paths() -> dict[str, str]:
    """The code path NumPy runs each of the simulator's float64 functions on (``X86_V3``, ``baseline``, ...)."""
    try:
        from numpy._core._multiarray_umath import __cpu_targets_info__ as info
    except ImportError:  # another NumPy: nothing to say
        return {}
    return {f: info.get(f, {}).get(sig, {}).get("current", "") for f, sig in _MATH.items()}


def _warn_if_avx512() -> None:
    on = [f for f, path in numpy_math_paths().items() if "AVX512" in path or "X86_V4" in path]
    if on:
        warnings.warn(f"NumPy runs {', '.join(on)} on its AVX-512 code here, so the simulated bytes will differ "
                      "from other machines' (import mmx_bench before numpy, or set NPY_DISABLE_CPU_FEATURES)",
                      stacklevel=3)


def simulate_dataset(out: Path, cfg: DataConfig, workers: int = 2, progress: bool = True,
                     overwrite: bool = False) -> Path:
    """Simulate ``cfg``'s dataset into folder ``out`` (atomically) and return its path.

    An existing dataset made with the same settings is returned as is; anything else
    already at ``out`` is replaced only with ``overwrite=True``.
    """
    out = Path(out)
    source = source_of(cfg)
    if out.exists() and not overwrite:
        try:
            existing = open_dataset(out)
        except DatasetError as e:
            raise DatasetError(f"{out}: exists and is not a valid dataset ({e}); pass overwrite=True") from None
        if existing.manifest.get("source") == source:
            return out
        raise DatasetError(f"{out}: holds a dataset made with other settings "
                           f"({existing.manifest.get('source')}); pass overwrite=True to replace it")
    _warn_if_avx512()
    chunks = plan(cfg)
    sizes = {s: n for s, (n, _) in split_sizes(cfg).items()}
    maps = {s: sorted({c.map_id for c in chunks if c.split == s}) for s in SPLITS}
    t0 = time.perf_counter()
    with DatasetWriter(out, sizes, geometry, {"source": source, "maps": maps}, overwrite=overwrite) as w:
        by_map: dict[int, list[Chunk]] = {}
        for c in chunks:
            by_map.setdefault(c.map_id, []).append(c)
        items = sorted(by_map.values(), key=lambda cs: -sum(c.n for c in cs))  # largest first (stable)
        jobs = [(cfg, cs, str(w.tmp)) for cs in items]
        bar = tqdm(total=sum(sizes.values()), unit="frame", desc=f"simulate {out.name}", disable=not progress,
                   file=sys.stderr)
        if workers <= 1:
            for j in jobs:
                bar.update(_work(j))
        else:
            ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
            with ctx.Pool(workers) as pool:
                for n in pool.imap_unordered(_work, jobs):
                    bar.update(n)
        bar.close()
        path = w.finish()
    if progress:
        dt = time.perf_counter() - t0
        print(f"simulated {sum(sizes.values())} frames in {dt:.1f} s ({sum(sizes.values()) / dt:.0f} frames/s, "
              f"{workers} workers) -> {path}", file=sys.stderr)
    return path
