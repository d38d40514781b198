"""The simulator: sensor geometry, the expert's steering, determinism."""

from __future__ import annotations

import dataclasses
import os
import platform
import subprocess
import sys
import warnings
from pathlib import Path

import conftest_data
import numpy as np
import pytest
from conftest_data import TINY
from scipy.ndimage import gaussian_filter

from mmx_bench import sensors
from mmx_bench.config import SimConfig
from mmx_bench.data.bins import bin_counts
from mmx_bench.data.format import open_dataset
from mmx_bench.sim import layout, rays, render, textures, world
from mmx_bench.sim.driver import drive
from mmx_bench.sim.generate import plan, simulate_dataset

OWN_COLOURS = SimConfig(wall_floor_contrast=1.0)  # floors and baseboards in their own colours, not the pale default

tiny_dataset = conftest_data.tiny_dataset  # the session fixture (tests/conftest_data.py)


def _world_from_grid(free: np.ndarray, origin: np.ndarray) -> world.World:
    """A map's materials and lighting with the walls of ``free`` and no obstacles."""
    w = world.make_world(np.random.default_rng(0), textures.make_style(np.random.default_rng(0)), 40.0)
    p0, p1, n = layout.wall_segments(free, origin)
    tdir = (p1 - p0) / np.linalg.norm(p1 - p0, axis=1, keepdims=True)
    return dataclasses.replace(w, p0=p0, p1=p1, normal=n, height=np.full(len(p0), w.style.ceiling_h),
                               family=np.zeros(len(p0), dtype=np.int64), u0=(p0 * tdir).sum(1), free=free,
                               origin=origin)


def _grid(rects: list[tuple[float, float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
    origin = np.array([-20.0, -20.0])
    free = np.zeros((400, 400), dtype=bool)
    for x0, y0, x1, y1 in rects:
        layout.carve(free, origin, np.array([x0, y0]), np.array([x1, y1]))
    return free, origin


def test_wall_at_known_distance_gives_range_in_right_rings_and_columns() -> None:
    # a room whose far wall is 5 m ahead (x = 5), side walls 15 m away
    w = _world_from_grid(*_grid([(-3.0, -15.0, 5.0, 15.0)]))
    r = render.Renderer(w, np.random.default_rng(0))
    lidar = r.lidar(np.array([0.0, 0.0, 0.0]))
    rng_m = lidar[0] * render.MAX_RANGE_M
    el = render.LIDAR_EL
    az = render.LIDAR_AZ
    # straight ahead: column 224 covers (0.4, 0] deg, 225 covers (0, -0.4]
    for col in (224, 225):
        for ring in range(sensors.LIDAR_RINGS):
            z_at_wall = render.LIDAR_HEIGHT + 5.0 / np.cos(az[col]) * np.tan(el[ring])
            if z_at_wall >= 0:  # rings from +15 down to -5 deg reach the wall
                expect = 5.0 / np.cos(az[col]) / np.cos(el[ring])
            else:  # steeper rings hit the floor first
                expect = render.LIDAR_HEIGHT / np.sin(-el[ring])
            assert abs(rng_m[ring, col] - expect) < 0.08, (ring, col, rng_m[ring, col], expect)
    # the wall returns reflectivity, but for the model's random dropouts (0.3 % of cells, both channels 0)
    wall = lidar[:, :11, 200:250]
    assert (wall[1] > 0).mean() > 0.98 and ((wall[1] > 0) | (wall[0] == 0)).all()
    # 45 deg to the left the horizontal rings see the wall at 5 / cos(45 deg)
    col45 = int(np.argmin(np.abs(np.degrees(az) - 45.0)))
    assert abs(rng_m[7, col45] - 5.0 / np.cos(az[col45]) / np.cos(el[7])) < 0.08
    # far to the sides the side walls are 15 m away: longer than ahead
    assert rng_m[7, 5] > 12.0 and rng_m[7, 444] > 12.0


def test_left_turn_ahead_shows_on_the_left_in_lidar_and_cameras() -> None:
    # a corridor along +x that turns left (north) at x = 10
    free, origin = _grid([(-5.0, -1.0, 11.0, 1.0), (9.0, -1.0, 11.0, 15.0)])
    w = _world_from_grid(free, origin)
    pose = np.array([8.5, 0.0, 0.0])
    r = render.Renderer(w, np.random.default_rng(0))
    rng_m = r.lidar(pose)[0] * render.MAX_RANGE_M
    ring = 5  # +5 deg: sees walls, not the floor
    # azimuth +30..+60 deg (columns 75..150) looks into the side corridor, -30..-60 at a wall
    left, right = rng_m[ring, 75:150], rng_m[ring, 300:375]
    assert np.median(left) > 2.0 * np.median(right)
    # the cameras' ray depths: the left camera looks into the side corridor
    dirs = layout.rotate(render.CAM_DIRS, 0.0).reshape(-1, 2)
    s = render.surfaces(w, pose[:2], dirs, render.CAM_RISE, render.CAM_HEIGHT,
                        rays.visible_segments(w, pose[:2], 0.0, render.MAX_RANGE_M), r.cam_falloff)
    depth = s.t[sensors.CAM_H // 2 - 10].reshape(3, sensors.CAM_W)  # a row above the horizon
    half = sensors.CAM_W // 2  # the left camera's right half looks at +30..+60 deg
    assert np.median(depth[0, half:]) > 2.0 * np.median(depth[2, :half])
    # and the mirrored corridor (a right turn) mirrors the result
    w2 = _world_from_grid(*_grid([(-5.0, -1.0, 11.0, 1.0), (9.0, -15.0, 11.0, 1.0)]))
    rng2 = render.Renderer(w2, np.random.default_rng(0)).lidar(pose)[0] * render.MAX_RANGE_M
    assert np.median(rng2[ring, 300:375]) > 2.0 * np.median(rng2[ring, 75:150])


def test_camera_images_are_textured_and_exposed() -> None:
    w = world.make_world(np.random.default_rng(1), textures.make_style(np.random.default_rng(0), OWN_COLOURS), 60.0)
    r = render.Renderer(w, np.random.default_rng(0))
    d = w.path[10] - w.path[0]
    cams = r.cameras(np.array([*w.path[0], np.arctan2(d[1], d[0])]))
    assert cams.shape == sensors.CAMS_SHAPE and cams.dtype == np.uint8
    for c in range(3):
        assert 40 < cams[c].mean() < 200 and cams[c].std() > 8  # neither black, white nor flat
    # the lit ceiling (upper half) is brighter than the floor (lower half) by more than sensor noise
    assert cams[:, :, : sensors.CAM_H // 2].mean() > cams[:, :, sensors.CAM_H // 2 :].mean() + 10


def test_camera_quality_settings_change_the_cameras_only() -> None:
    w = world.make_world(np.random.default_rng(1), textures.make_style(np.random.default_rng(0), OWN_COLOURS), 60.0)
    d = w.path[10] - w.path[0]
    pose = np.array([*w.path[0], np.arctan2(d[1], d[0])])

    def frame(**quality: float) -> tuple[np.ndarray, np.ndarray]:
        return render.Renderer(w, np.random.default_rng(0), **quality).frame(pose)

    def roughness(cams: np.ndarray) -> float:  # mean absolute difference of neighbouring pixels in a row
        return float(np.abs(np.diff(cams.astype(np.float32), axis=-1)).mean())

    sharp, lidar = frame()
    noisy, lidar_noisy = frame(noise_std=12.0)
    blurred, lidar_blurred = frame(blur_px=1.5)
    np.testing.assert_array_equal(lidar_noisy, lidar)  # the LiDAR's draws do not move
    np.testing.assert_array_equal(lidar_blurred, lidar)
    assert roughness(noisy) > roughness(sharp) + 3 and roughness(blurred) < 0.7 * roughness(sharp)
    assert abs(float(blurred.mean()) - float(sharp.mean())) < 2  # blur keeps the exposure
    # each camera blurs within its own image: the left camera blurred is the blur of the left camera alone
    quiet = {"noise_std": 0.0}
    left_sharp = render.Renderer(w, np.random.default_rng(0), **quiet).cameras(pose)[0].astype(np.float32)
    left_blurred = render.Renderer(w, np.random.default_rng(0), blur_px=1.5, **quiet).cameras(pose)[0]
    expected = gaussian_filter(left_sharp, sigma=(0, 1.5, 1.5), mode="nearest", truncate=3.0)
    assert np.abs(left_blurred - expected).max() <= 2  # uint8 rounding before and after the blur


def test_wall_floor_contrast_changes_what_the_cameras_see_only() -> None:
    """A low-contrast building: floor and baseboards take the walls' paint for the cameras; the LiDAR is unchanged."""
    def frame(contrast: float) -> tuple[np.ndarray, np.ndarray]:
        style = textures.make_style(np.random.default_rng(0), SimConfig(wall_floor_contrast=contrast))
        w = world.make_world(np.random.default_rng(1), style, 60.0)
        d = w.path[10] - w.path[0]
        return render.Renderer(w, np.random.default_rng(0), noise_std=0.0).frame(
            np.array([*w.path[0], np.arctan2(d[1], d[0])]))

    def edges_below(cams: np.ndarray) -> float:  # vertical grey-level steps in the images' lower half
        grey = cams.astype(np.float32).mean(axis=1)[:, sensors.CAM_H // 2 :]
        return float(np.abs(np.diff(grey, axis=1)).mean())

    own, lidar = frame(1.0)
    low, lidar_low = frame(0.2)
    np.testing.assert_array_equal(lidar_low, lidar)  # ranges and reflectivities are the materials' own
    # the wall's foot (baseboard, floor tiles) fades: the lower half's edges weaken (measured 9.5 -> 2.5)
    assert edges_below(low) < 0.5 * edges_below(own)


def test_expert_steering_looks_like_the_papers() -> None:
    style = textures.make_style(np.random.default_rng(0))
    steer = np.concatenate([drive(world.make_world(np.random.default_rng(m), style, 120.0), 500,
                                  np.random.default_rng(m)).steer for m in range(4)])
    assert steer.min() >= -1 and steer.max() <= 1
    counts = bin_counts(steer)
    assert (counts > 0.03 * len(steer)).all(), counts  # all 7 bins populated
    assert (steer == 0).mean() > 0.1  # a released stick: exact zeros
    assert (np.abs(steer) == 1).mean() > 0.03  # end stops in sharp turns


def test_expert_stays_in_free_space() -> None:
    style = textures.make_style(np.random.default_rng(0))
    w = world.make_world(np.random.default_rng(5), style, 120.0)
    rec = drive(w, 800, np.random.default_rng(5))
    assert np.mean([w.free_at(float(x), float(y)) for x, y in rec.pose[:, :2]]) > 0.99


def test_a_changed_habit_leaves_the_episode_starts_alone() -> None:
    # separate random streams: a probe that changes the swerve rate changes only the swerves
    style = textures.make_style(np.random.default_rng(0))
    w = world.make_world(np.random.default_rng(2), style, 40.0)

    def starts(swerve_every_s: float) -> np.ndarray:
        rec = drive(w, 1500, np.random.default_rng(7), SimConfig(swerve_every_s=swerve_every_s))
        first = np.r_[0, np.flatnonzero(np.diff(rec.time) > 1.0) + 1]  # episodes are 10 s apart on the clock
        return rec.pose[first]

    a, b = starts(20.0), starts(4.0)
    n = min(len(a), len(b))
    assert n >= 3, (len(a), len(b))
    assert not np.array_equal(drive(w, 1500, np.random.default_rng(7), SimConfig(swerve_every_s=4.0)).steer,
                              drive(w, 1500, np.random.default_rng(7), SimConfig(swerve_every_s=20.0)).steer)
    np.testing.assert_array_equal(a[:n], b[:n])


def test_chunk_plan_covers_every_frame_once() -> None:
    chunks = plan(TINY)
    for split in ("train", "val", "test"):
        rows = np.concatenate([np.arange(c.offset, c.offset + c.n) for c in chunks if c.split == split])
        assert np.array_equal(np.sort(rows), np.arange(getattr(TINY, split)))


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_dataset_whatever_the_workers(tiny_dataset: Path, tmp_path: Path) -> None:
    again = simulate_dataset(tmp_path / "again", TINY, workers=2, progress=False)
    a, b = _files(tiny_dataset), _files(again)
    a.pop("figures/montage_test.png", None)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


def test_other_seed_gives_other_data(tmp_path: Path) -> None:
    cfg = dataclasses.replace(TINY, train=8, val=4, test=4, maps_train=1, seed=4)
    cfg2 = dataclasses.replace(cfg, seed=5)
    a = simulate_dataset(tmp_path / "a", cfg, workers=1, progress=False)
    b = simulate_dataset(tmp_path / "b", cfg2, workers=1, progress=False)
    assert (a / "train/cams.npy").read_bytes() != (b / "train/cams.npy").read_bytes()


# A child that reports the kernels it runs on, then simulates the tiny profile through the command line.
_CHILD = """
import sys
import mmx_bench
import threadpoolctl
from mmx_bench.cli import main
from mmx_bench.sim.generate import numpy_math_paths
blas = [i.get("architecture") for i in threadpoolctl.threadpool_info() if i["internal_api"] == "openblas"]
print("KERNELS", blas[0] if blas else "none", numpy_math_paths()["sin"], flush=True)
sys.exit(main())
"""


@pytest.mark.slow  # the tiny profile's dataset three times, about 30 s
@pytest.mark.skipif(platform.machine() != "x86_64", reason="the BLAS core types and NumPy dispatch names are x86's")
def test_same_seed_gives_the_same_bytes_whatever_the_cpu_kernels(tmp_path: Path) -> None:
    # Each child takes other kernels: OpenBLAS's for an old CPU (no FMA), NumPy without its AVX2 paths
    # (and without AVX-512, as the suite's default). Before the simulator gave up ``@``, the BLAS one
    # changed the tiny dataset's fingerprint (a rounding that flips a stored byte is rare: 112 frames did not show it).
    envs = [{}, {"OPENBLAS_CORETYPE": "Sandybridge"},
            {"NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"}]
    prints, kernels = set(), []
    for i, extra in enumerate(envs):
        out = tmp_path / str(i)
        run = subprocess.run([sys.executable, "-c", _CHILD, "data", "simulate", "--profile", "tiny", "--out", str(out)],
                             env={**os.environ, **extra}, capture_output=True, text=True)
        assert run.returncode == 0, run.stderr[-2000:]
        kernels.append(next(ln for ln in run.stdout.splitlines() if ln.startswith("KERNELS")).split()[1:])
        prints.add(open_dataset(out).fingerprint)
    _, (blas_old, _), (_, sin_base) = kernels  # the children really ran on the kernels asked for
    assert blas_old == "Sandybridge", kernels
    assert sin_base.startswith("baseline"), kernels
    assert len(prints) == 1, prints


def test_the_simulator_does_no_matrix_products() -> None:
    # BLAS picks its kernels by CPU and they round differently, so a matrix product (or a norm of a whole
    # array, which is a dot product) would make the simulated bytes depend on the machine
    import re

    product = re.compile(r"[\w)\]]\s*@\s*[\w(\[]|np\.(dot|matmul|einsum|inner|tensordot|vdot)\b|\.dot\(")
    hits = []
    for path in sorted(Path(rays.__file__).parent.glob("*.py")):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if product.search(code) or ("linalg.norm(" in code and "axis=" not in code):
                hits.append(f"{path.name}:{n}: {line.strip()}")
    assert hits == []


def test_rotate_turns_counter_clockwise() -> None:
    got = layout.rotate(np.array([[1.0, 0.0], [0.0, 2.0]]), np.pi / 2)
    assert np.allclose(got, [[0.0, 1.0], [-2.0, 0.0]])


@pytest.mark.parametrize("bad", [{"train": 5, "maps_train": 6}, {"maps_val": 0}])
def test_impossible_sizes_are_refused(bad: dict, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="maps"):
        simulate_dataset(tmp_path / "x", dataclasses.replace(TINY, **bad), workers=1, progress=False)
    assert not (tmp_path / "x").exists()


def test_the_simulator_warns_when_numpy_runs_its_avx512_math(monkeypatch: pytest.MonkeyPatch) -> None:
    from mmx_bench.sim import generate

    monkeypatch.setattr(generate, "numpy_math_paths", lambda: {"sin": "X86_V4", "cos": "baseline(X86_V2)"})
    with pytest.warns(UserWarning, match="NumPy runs sin on its AVX-512 code"):
        generate._warn_if_avx512()
    monkeypatch.setattr(generate, "numpy_math_paths", lambda: {"sin": "X86_V3"})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails the test
        generate._warn_if_avx512()


def test_obstacle_settings_place_more_obstacles_and_default_to_version_5s_constants() -> None:
    """Obstacle density is a lever of the calibration: lower thresholds put boxes and pillars on the short legs too."""
    from dataclasses import replace

    from mmx_bench.config import SimConfig
    from mmx_bench.sim.textures import FAMILY_WALL, make_style
    from mmx_bench.sim.world import make_world

    def obstacle_segments(sim: SimConfig) -> int:
        st = make_style(np.random.default_rng(0), sim)
        return sum(int(np.sum(make_world(np.random.default_rng(k), st, 100.0).family != FAMILY_WALL)) for k in range(6))

    default = SimConfig()
    assert (default.obstacle_min_leg_m, default.obstacle_margin_m, default.obstacle_every_m) == (5.5, 2.5, 6.0)
    more = replace(default, obstacle_min_leg_m=3.0, obstacle_margin_m=1.0, obstacle_every_m=3.0)
    assert obstacle_segments(more) > 2 * obstacle_segments(default) > 0
