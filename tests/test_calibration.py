"""The simulator's calibration knobs (config.SimConfig) and the fitness report of docs/design.md section 8."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from mmx_bench.config import ConfigError, SimConfig
from mmx_bench.data.bins import PAPER_BIN_PERCENT
from mmx_bench.data.cli import sim_override
from mmx_bench.report import fitness
from mmx_bench.report.tables import RunIndex
from mmx_bench.sim import textures, world
from mmx_bench.sim.driver import drive, habit_floor


def _drive(habits: SimConfig, n: int = 600, legs: tuple[float, float] = (5.0, 16.0)):
    style = textures.make_style(np.random.default_rng(0), dataclasses.replace(habits, leg_lo=legs[0], leg_hi=legs[1]))
    return [drive(world.make_world(np.random.default_rng(m), style, 120.0), n, np.random.default_rng(m), habits)
            for m in range(3)]


def _lateral_offsets(rec, w) -> np.ndarray:
    """Distance of each rig pose from the nearest point of the route's centre line."""
    d = np.linalg.norm(rec.pose[:, None, :2] - w.path[None, ::4], axis=2)
    return d.min(1)


def test_swerves_off_keeps_the_truck_closer_to_its_path() -> None:
    style = textures.make_style(np.random.default_rng(0))
    w = world.make_world(np.random.default_rng(3), style, 120.0)
    with_sw = drive(w, 600, np.random.default_rng(3), SimConfig(swerve_every_s=2.0))
    without = drive(w, 600, np.random.default_rng(3), SimConfig(swerve_every_s=0.0))
    assert np.mean(_lateral_offsets(without, w)) < np.mean(_lateral_offsets(with_sw, w))


def test_a_lower_saturation_threshold_pushes_to_the_stop_more_often() -> None:
    hard = np.concatenate([r.steer for r in _drive(SimConfig(saturate_above=0.9))])
    soft = np.concatenate([r.steer for r in _drive(SimConfig(saturate_above=0.5))])
    assert (np.abs(soft) == 1).mean() > (np.abs(hard) == 1).mean()


def test_habit_floor_is_what_the_demand_cannot_explain() -> None:
    rng = np.random.default_rng(0)
    demand = rng.uniform(-1, 1, 20000).astype(np.float32)
    assert habit_floor(np.tanh(2 * demand), demand) < 1e-4  # a function of the demand: no floor
    noisy = np.tanh(2 * demand) + rng.normal(0, 0.1, demand.shape)
    assert habit_floor(noisy, demand) == pytest.approx(0.01, rel=0.1)  # the hand's noise is all of it


def test_a_slower_hand_raises_the_habit_floor() -> None:
    def floor(lag_s: float) -> float:
        recs = _drive(SimConfig(lag_s=lag_s))
        return habit_floor(np.concatenate([r.steer for r in recs]), np.concatenate([r.demand for r in recs]))

    assert floor(0.6) > 2 * floor(0.1)


def test_a_right_pulling_trim_makes_small_left_corrections_outnumber_small_right_ones() -> None:
    steer = np.concatenate([r.steer for r in _drive(SimConfig(steer_trim=0.05, swerve_every_s=0.0))])
    small_left, small_right = ((steer < 0) & (steer > -0.33)).mean(), ((steer > 0) & (steer < 0.33)).mean()
    assert small_left > 1.2 * small_right
    assert steer.min() >= -1 and steer.max() <= 1


def test_shorter_legs_give_more_turning() -> None:
    long = np.concatenate([r.steer for r in _drive(SimConfig(), legs=(10.0, 16.0))])
    short = np.concatenate([r.steer for r in _drive(SimConfig(), legs=(3.0, 6.0))])
    assert (np.abs(short) > 0.67).mean() > (np.abs(long) > 0.67).mean()


def test_offset_tolerance_leaves_more_frames_at_exactly_zero() -> None:
    strict = np.concatenate([r.steer for r in _drive(SimConfig(swerve_every_s=0.0, offset_tolerance_m=0.0))])
    lenient = np.concatenate([r.steer for r in _drive(SimConfig(swerve_every_s=0.0, offset_tolerance_m=0.35))])
    assert (lenient == 0).mean() > (strict == 0).mean()


def test_sim_override_refuses_unknown_keys_and_bad_values() -> None:
    assert sim_override(SimConfig(), "look_ahead_scale=2").look_ahead_scale == 2.0
    assert sim_override(SimConfig(), "steer_trim=-0.05").steer_trim == -0.05
    with pytest.raises(ConfigError, match="KEY one of"):
        sim_override(SimConfig(), "lookahead=2")
    with pytest.raises(ConfigError, match="not a number"):
        sim_override(SimConfig(), "lag_s=fast")
    with pytest.raises(ConfigError, match="> 0"):
        sim_override(SimConfig(), "lag_s=0")
    with pytest.raises(ConfigError, match="leg_lo 8 > leg_hi 7"):
        sim_override(SimConfig(), "leg_lo=8")


def test_steering_labels_are_the_labels_of_the_simulated_dataset(tmp_path) -> None:
    from mmx_bench.data.format import open_dataset
    from mmx_bench.sim.generate import simulate_dataset, steering_labels
    from tests.conftest_data import TINY

    cfg = dataclasses.replace(TINY, sim=SimConfig(steer_trim=0.02))
    ds = open_dataset(simulate_dataset(tmp_path / "d", cfg, workers=1, progress=False))
    for split in ("train", "test"):
        np.testing.assert_array_equal(steering_labels(cfg, split), np.asarray(ds.split(split).steer))


# --- the fitness report ------------------------------------------------------------------
def _run(metrics: dict[str, float]) -> SimpleNamespace:
    return SimpleNamespace(data=SimpleNamespace(metrics=metrics, tags={}, params={}))


class _DS:
    """A dataset stand-in: the paper's histogram in every split."""

    splits = ("train", "val", "test")
    fingerprint = "f" * 8

    def split(self, name: str) -> SimpleNamespace:
        edges = [-0.9, -0.5, -0.1, 0.0, 0.1, 0.5, 0.9]
        return SimpleNamespace(steer=np.repeat(edges, [int(10 * p) for p in PAPER_BIN_PERCENT]).astype(np.float32))


def _index(single: list[float], three: list[float], lidar: list[float], window: list[float]) -> RunIndex:
    runs = {}
    for s, (a, b, c, d) in enumerate(zip(single, three, lidar, window, strict=True)):
        runs[("single_camera", s)] = _run({"test_mse_case0": a})
        runs[("three_cameras", s)] = _run({"test_mse_case0": b})
        runs[("lidar_only", s)] = _run({"test_mse_case0": c})
        runs[("windows", s)] = _run({"test_mse_window_chosen": d})
        runs[("baseline_clean", s)] = _run({"test_mse_case0": 0.02, **{f"test_mse_case{k}": 0.02 + 0.01 * k
                                                                        for k in range(1, 6)}})
    runs[("lidar_only_2x", 0)] = _run({"test_mse_case0": lidar[0] * 1.01})
    return RunIndex(runs)


def test_fitness_rows_judge_each_band() -> None:
    rows = {r.id: r for r in fitness.fitness_rows(_index([0.048] * 3, [0.036] * 3, [0.02] * 3, [0.025] * 3), _DS())}
    assert rows["single_over_three"].measured == pytest.approx(0.048 / 0.036) and rows["single_over_three"].ok == "yes"
    assert rows["lidar_over_single"].ok == "yes" and rows["best_window_over_lidar"].measured == pytest.approx(1.25)
    assert rows["histogram_tv"].measured < 0.01 and rows["histogram_tv"].ok == "yes"
    assert rows["clean_baseline_worst_over_clean"].measured == pytest.approx(0.07 / 0.02)
    assert rows["fewest_frames_per_bin"].ok == "yes"
    # no 2x run for three_cameras: missing; one seed: no spread to judge by
    assert rows["schedule_x2_three_cameras"].ok == "missing"
    one = {r.id: r for r in fitness.fitness_rows(_index([0.05], [0.04], [0.02], [0.03]), _DS())}
    assert one["schedule_x2_lidar_only"].ok == "n/a"
    rows = {r.id: r for r in fitness.fitness_rows(_index([0.1] * 2, [0.05] * 2, [0.01] * 2, [0.03] * 2), _DS())}
    assert rows["single_over_three"].ok == "no" and rows["lidar_over_single"].ok == "no"
    assert rows["best_window_over_lidar"].ok == "no"
    # each seed's own ratio beside the ratio of the means, so one seed's luck against the band is visible
    assert rows["single_over_three"].note.endswith("; per seed 2 / 2")
    assert "per seed" not in one["single_over_three"].note  # one seed: its ratio is the measured value


def test_schedule_row_compares_the_change_with_the_seed_spread() -> None:
    idx = _index([0.05] * 3, [0.04] * 3, [0.020, 0.022, 0.024], [0.03] * 3)
    row = {r.id: r for r in fitness.fitness_rows(idx, _DS())}["schedule_x2_lidar_only"]
    # seed 0 with twice the epochs against seed 0 (not against the mean of the seeds)
    assert row.high == pytest.approx(0.002) and row.measured == pytest.approx(0.0202 - 0.020)
    assert row.ok == "yes" and row.n_seeds == 1 and not math.isnan(row.measured)


def test_ratios_use_the_seeds_both_networks_have_and_a_missing_case_is_missing() -> None:
    idx = _index([0.05, 0.07], [0.04, 0.04], [0.02, 0.02], [0.03, 0.03])
    del idx.runs[("three_cameras", 1)]
    rows = {r.id: r for r in fitness.fitness_rows(idx, _DS())}
    assert rows["single_over_three"].measured == pytest.approx(0.05 / 0.04) and rows["single_over_three"].n_seeds == 1
    del idx.runs[("baseline_clean", 0)].data.metrics["test_mse_case3"]
    assert math.isnan({r.id: r for r in fitness.fitness_rows(idx, _DS())}["clean_baseline_worst_over_clean"].measured)


def test_fitness_reads_only_the_reference_networks_never_the_methods_under_test() -> None:
    # the science rule: the references alone judge the simulator, so MMEN/BL/NG/SD runs beside them change nothing
    idx = _index([0.05] * 3, [0.04] * 3, [0.02] * 3, [0.03] * 3)
    before = fitness.fitness_rows(idx, _DS())
    for net in ("mmen", "baseline", "netgated", "sensor_dropout", "mmen_top2"):
        for s in range(3):
            idx.runs[(net, s)] = _run({f"test_mse_case{k}": 9.0 for k in range(6)} | {"test_mse_window_chosen": 9.0})
    idx.read.clear()
    assert repr(fitness.fitness_rows(idx, _DS())) == repr(before)
    refs = {key for key, _ in fitness.REFERENCES.values()}
    assert idx.read <= refs | {f"{r}_2x" for r in refs} | {"baseline_clean"}, idx.read
