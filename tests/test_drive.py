"""Closed-loop driving (docs/design.md section 8b): schedules, interventions, policies, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from mmx_bench.cli import main
from mmx_bench.config import DriveConfig, load_profile
from mmx_bench.data.format import Dataset, DatasetError
from mmx_bench.drive.episodes import DriveMap, EpisodeLog, heading_error, plan_episodes, run_episodes
from mmx_bench.drive.expert import expert_logs, least_clearance, where_it_intervened
from mmx_bench.drive.metrics import episode_metrics, summarise
from mmx_bench.drive.policies import constant_policy, expert_policy, network_policy
from mmx_bench.drive.run import drive_networks, family_metrics, simulated_config
from mmx_bench.drive.schedules import SCHEDULES, make_schedule
from mmx_bench.nets import create_network
from mmx_bench.sensors import NO_CAMERA
from mmx_bench.sim.generate import split_maps
from mmx_bench.sim.route import PATH_DS, PLAN_CLEARANCE_M
from mmx_bench.sim.truck import HZ

PROFILE = load_profile("tiny")
CFG = DriveConfig(starts_per_map=2, duration_s=12.0, takeover_s=1.0)


@pytest.fixture(scope="module")
def maps() -> list[DriveMap]:
    # the tiny profile's test map and the cpu profile's first: two building layouts
    cpu = load_profile("cpu")
    return [DriveMap(w, pace) for w, pace in split_maps(PROFILE.data, "test") + split_maps(cpu.data, "test")[:1]]


def only(episodes, name):
    return [e for e in episodes if e.schedule.name == name]


def test_schedules_are_seeded_whole_or_mixed_in_4_to_8_s_segments() -> None:
    for seed in range(20):
        s = make_schedule("mixed", 200, HZ, np.random.default_rng(seed))
        cuts = np.flatnonzero(np.diff(s.case)) + 1
        lengths = np.diff(np.r_[0, cuts, 200])
        assert all(4 * HZ <= n <= 8 * HZ for n in lengths[:-1]) and lengths[-1] <= 8 * HZ
        assert np.all(s.case[cuts] != s.case[cuts - 1])  # a new case each time
        assert np.all(s.cam_off[s.case != 1] == NO_CAMERA)  # case 1 may disable no camera, too
    w = make_schedule("case1", 50, HZ, np.random.default_rng(3))
    assert set(w.case) == {1} and len(set(w.cam_off)) == 1
    with pytest.raises(ValueError, match="failure schedule 'case9'"):
        make_schedule("case9", 10, HZ, np.random.default_rng(0))


@pytest.mark.xfail(strict=True, reason="known defect (docs/calibration.md round 5): the expert keeps its "
                   "tolerated offset while passing obstacles (0.17-0.27 m, inside drive.clearance_m 0.3 m); on "
                   "round 5's maps one of these four episodes intervenes once (the test below mends it)")
def test_the_expert_as_driver_never_intervenes(maps) -> None:
    logs, _ = run_episodes(expert_policy, maps, only(plan_episodes(maps, CFG), "case0"), CFG, PROFILE.data.sim)
    assert len(logs) == 2 * len(maps)
    s = summarise(logs, CFG.takeover_s)
    assert s["interventions"] == 0 and s["collisions"] == 0 and s["autonomy_mean"] == 1.0
    assert s["distance_m"] > 10 * len(logs) and s["mean_abs_offset_m"] < 0.4


@pytest.mark.parametrize("mend", [{"tolerance_near_obstacles": 0.0},
                                  {"plan_horizon_s": 3.2}])
def test_the_mended_expert_needs_no_intervention_on_these_maps(maps, mend) -> None:
    # not yet the data's settings (docs/calibration.md round 5): the episode above that intervened does not
    habits = replace(PROFILE.data.sim, **mend)
    logs = expert_logs(maps, only(plan_episodes(maps, CFG), "case0"), CFG, habits)
    s = summarise(logs, CFG.takeover_s)
    assert s["interventions"] == 0 and s["collisions"] == 0 and s["distance_m"] > 10 * len(logs)
    if "plan_horizon_s" in mend:  # the planning expert keeps its clearance, to the grid's 0.1 m
        assert least_clearance(maps, logs) >= PLAN_CLEARANCE_M - 0.1


def test_the_expert_alone_logs_what_run_episodes_logs_and_says_where_it_intervened(maps, capsys) -> None:
    eps = only(plan_episodes(maps, CFG), "case0")
    slow, _ = run_episodes(expert_policy, maps, eps, CFG, PROFILE.data.sim)
    fast = expert_logs(maps, eps, CFG, PROFILE.data.sim)
    for a, b in zip(slow, fast, strict=True):
        for f in ("pose", "after", "command", "executed", "expert", "intervention", "collision", "offset", "speed"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    places = where_it_intervened(maps, fast)
    assert sum(places.values()) == sum(int(g.intervention.sum()) for g in fast) == 1  # the known defect
    assert places["at an obstacle"] == 1  # cpu test map 0 (docs/calibration.md round 5)
    assert 0.0 < least_clearance(maps, fast) < CFG.clearance_m
    assert main(["data", "expert-drive", "--profile", "tiny", "--starts", "1", "--seconds", "4"]) == 0
    assert "test: 1 episodes of 4 s on 1 maps" in capsys.readouterr().out


def test_a_constant_zero_policy_intervenes_at_the_first_turn(maps) -> None:
    logs, _ = run_episodes(constant_policy(0.0), maps, only(plan_episodes(maps, CFG), "case0"), CFG,
                           PROFILE.data.sim)
    for g in logs:
        r = maps[g.episode.map_index].route
        k = g.episode.start
        # the first turn ahead: where the path's direction has turned by 45 degrees from the start's
        turned = [j for j in range(k, r.n) if abs((r.head[j] - r.head[k] + math.pi) % (2 * math.pi) - math.pi)
                  > math.radians(45)]
        assert turned and g.intervention.any()
        t = int(np.flatnonzero(g.intervention)[0])
        d = np.hypot(*(r.ref[k:] - g.pose[t, :2]).T)
        at = k + int(d.argmin())
        assert abs(at - turned[0]) * PATH_DS < 2.0, (at, turned[0])


def test_schedules_and_starts_are_the_same_for_every_network(maps) -> None:
    a, b = plan_episodes(maps, CFG), plan_episodes(maps, CFG)
    assert [e.schedule.name for e in a] == [n for _ in range(2 * len(maps)) for n in SCHEDULES]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.schedule.case, y.schedule.case) and x.start == y.start
    eps = only(a, "mixed")
    la, _ = run_episodes(constant_policy(0.0), maps, eps, CFG, PROFILE.data.sim)
    lb, _ = run_episodes(expert_policy, maps, eps, CFG, PROFILE.data.sim)
    for x, y in zip(la, lb, strict=True):  # what each policy met at step t is the schedule's case at t
        n = min(len(x.case), len(y.case))
        assert np.array_equal(x.case[:n], y.case[:n]) and np.array_equal(x.case, x.episode.schedule.case[:len(x.case)])


def test_the_same_seed_drives_the_same_way_and_the_inputs_are_masked(maps) -> None:
    torch.manual_seed(0)
    net = create_network("baseline").eval()
    eps = only(plan_episodes(maps, CFG), "case2")[:1]  # LiDAR off
    seen = []

    def spy(cams, lidar, expert):
        seen.append(float(lidar.abs().sum()))
        return network_policy(net.forward_aux)(cams, lidar, expert)

    cfg = replace(CFG, duration_s=3.0)
    (a,), frames = run_episodes(spy, maps, eps, cfg, PROFILE.data.sim, render_seed=1, keep_frames=0)
    (b,), _ = run_episodes(network_policy(net.forward_aux), maps, eps, cfg, PROFILE.data.sim, render_seed=1)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.command, b.command)
    assert seen and max(seen) == 0.0  # case 2: the network saw no LiDAR
    assert len(frames) == len(a.speed) and frames[0][0].dtype == np.uint8


def test_a_network_that_answers_nan_intervenes_and_does_not_crash(maps) -> None:
    eps = only(plan_episodes(maps, CFG), "case0")
    logs, _ = run_episodes(constant_policy(float("nan")), maps, eps, CFG, PROFILE.data.sim)
    s = summarise(logs, CFG.takeover_s)
    # the first step hands over, and again every time the takeover ends
    assert s["autonomy_mean"] < 0.5 and all(g.intervention[0] for g in logs)
    assert np.all(np.isfinite(np.concatenate([g.pose for g in logs])))


def test_autonomy_and_per_case_measures() -> None:
    ep = plan_episodes([], CFG)
    assert ep == []
    n = 50
    case = np.r_[np.zeros(30, np.int64), np.full(20, 2)]
    inter = np.zeros(n, bool)
    inter[[5, 40]] = True
    log = EpisodeLog(None, np.zeros((n, 3)), np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, -1),
                     case, np.ones(n, bool), inter, np.zeros(n, bool), np.full(n, 0.1), np.full(n, 1.0))
    m = episode_metrics(log, takeover_s=2.0)
    assert m["duration_s"] == pytest.approx(10.0) and m["distance_m"] == pytest.approx(10.0)
    assert m["autonomy"] == pytest.approx(1 - 2 * 2.0 / 10.0) and m["mean_abs_offset_m"] == pytest.approx(0.1)
    s = summarise([log], 2.0)
    assert s["interventions_per_100m"] == pytest.approx(20.0)
    assert s["interventions_case0"] == 1 and s["interventions_case2"] == 1
    assert s["interventions_per_100m_case0"] == pytest.approx(100 / 6.0) and "autonomy_mean_case0" not in s


def test_mixed_metrics_are_named_per_case() -> None:
    n = 40
    sched = make_schedule("mixed", n, HZ, np.random.default_rng(0))
    ep = type("E", (), {"schedule": sched})()
    log = EpisodeLog(ep, np.zeros((n, 3)), np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, -1),
                     sched.case, np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n), np.ones(n))
    m = family_metrics([log], "mixed", 1.0)
    assert m["autonomy_mean_mixed"] == 1.0
    assert {f"interventions_per_100m_mixed_case{c}" for c in np.unique(sched.case)} <= set(m)


def test_only_a_simulated_dataset_can_be_driven(tmp_path) -> None:
    with pytest.raises(DatasetError, match="needs a simulated dataset"):
        simulated_config(Dataset(tmp_path, {"source": {"generator": "mmx_bench.data.importers.rosbag"}}))
    with pytest.raises(DatasetError, match="simulator version"):
        simulated_config(Dataset(tmp_path, {"source": {"generator": "mmx_bench.sim", "sim_version": 1}}))


def test_an_imported_recording_is_refused_before_any_checkpoint_is_looked_for(tmp_path, monkeypatch) -> None:
    from mmx_bench.drive.run import drive_network
    from mmx_bench.train import checkpoints

    imported = Dataset(tmp_path, {"source": {"generator": "mmx_bench.data.importers.rosbag"}})
    monkeypatch.setattr(checkpoints, "open_dataset", lambda path: imported)

    def no_checkpoint(*args: object) -> None:
        raise AssertionError("the checkpoint was looked for before the dataset was refused")

    monkeypatch.setattr(checkpoints, "load_stage_net", no_checkpoint)
    with pytest.raises(DatasetError, match="no world to drive in"):
        drive_network("baseline", "tiny", 0, tmp_path)


def test_every_table3_network_drives() -> None:
    assert drive_networks() == ["lidar_only", "single_camera", "three_cameras", "baseline", "netgated",
                                "sensor_dropout", "lidar_gating", "mmen", "mmen_top2"]


def test_a_takeover_lasts_takeover_s_and_the_policy_then_has_the_wheel_again(maps) -> None:
    eps = only(plan_episodes(maps, CFG), "case0")[:1]
    (g,), _ = run_episodes(constant_policy(float("nan")), maps, eps, CFG, PROFILE.data.sim)
    steps = round(CFG.takeover_s * HZ)
    at = np.flatnonzero(g.intervention)
    assert len(at) > 2 and np.all(np.diff(at) == steps + 1)  # hand back, answer NaN, hand over again
    assert np.array_equal(np.flatnonzero(g.autonomous), at)
    m = episode_metrics(g, CFG.takeover_s)
    assert m["autonomy"] == pytest.approx(1 - len(at) * CFG.takeover_s / m["duration_s"])


def test_an_episode_sees_the_same_noise_whichever_episodes_drive_beside_it(maps) -> None:
    eps = only(plan_episodes(maps, CFG), "mixed")
    cfg = replace(CFG, duration_s=0.4)
    _, together = run_episodes(expert_policy, maps, eps, cfg, PROFILE.data.sim, render_seed=2, keep_frames=len(eps) - 1)
    _, alone = run_episodes(expert_policy, maps, eps[-1:], cfg, PROFILE.data.sim, render_seed=2, keep_frames=0)
    _, other = run_episodes(expert_policy, maps, eps[-1:], cfg, PROFILE.data.sim, render_seed=3, keep_frames=0)
    assert np.array_equal(together[0][0], alone[0][0]) and np.array_equal(together[1][0], alone[1][0])
    assert not np.array_equal(alone[0][0], other[0][0])  # another seed, other noise


def test_drive_cells_pool_seeds_and_rank_networks_within_a_case() -> None:
    from types import SimpleNamespace

    from mmx_bench.report import drive as report
    from mmx_bench.report.tables import RunIndex

    def run(metrics, tags=None):
        return SimpleNamespace(data=SimpleNamespace(metrics=metrics, tags=tags or {}), info=None)

    runs = {}
    for s, (mean, std) in enumerate([(0.8, 0.1), (0.6, 0.2)]):
        runs[("baseline@whole", s)] = run({"autonomy_mean_case0": mean, "autonomy_std_case0": std, "episodes_case0": 4,
                                           "interventions_case0": 2 + s, "distance_m_case0": 50.0,
                                           "collisions_case0": s, "mean_abs_offset_m_case0": 0.1},
                                          {"mmx.drive": "abc" if s == 0 else "old"})
    c = report.cell(RunIndex(runs), "baseline", "case0")
    assert c["autonomy_mean"] == pytest.approx(0.7) and c["n_seeds"] == 2 and c["episodes"] == 8
    # the std over all eight episodes, from each seed's mean and std over its four
    assert c["autonomy_std"] == pytest.approx(np.sqrt((4 * (0.1**2 + 0.8**2) + 4 * (0.2**2 + 0.6**2)) / 8 - 0.7**2))
    assert c["interventions_per_100m"] == pytest.approx(5.0) and c["collisions"] == 1
    assert report.cell(RunIndex(runs), "baseline", "mixed") is None
    # only drive runs of the profile's present drive settings count, and a newer stale one hides no current one
    from mmx_bench.drive.run import drive_digest
    from mmx_bench.report.commands import is_current

    keep = is_current("tiny", ("train", "drive"))
    now = drive_digest(load_profile("tiny").drive)
    assert keep(run({}, {"mmx.kind": "drive", "mmx.drive": now})) and keep(run({}, {"mmx.kind": "train"}))
    assert not keep(run({}, {"mmx.kind": "drive", "mmx.drive": "old"}))
    # three networks whose offline order is their driving order in case 0, reversed in case 2
    idx = {}
    for i, n in enumerate(("lidar_only", "baseline", "mmen")):
        idx[(n, 0)] = run({"test_mse_case0": 0.1 * (i + 1), "test_mse_case2": 0.1 * (i + 1)})
        idx[(f"{n}@whole", 0)] = run({"autonomy_mean_case0": 1.0 - 0.1 * i, "autonomy_mean_case2": 0.5 + 0.1 * i})
    q = report.offline_vs_closed_loop(RunIndex(idx), ["lidar_only", "baseline", "mmen"])
    assert q.measured == pytest.approx(0.0) and q.verdict == "not resolved"  # (1 + -1) / 2, one seed
    assert report.spearman([(1, 2), (2, 4), (3, 9)]) == pytest.approx(1.0) and report.spearman([(1, 1)] * 3) is None


def test_mmen_is_most_autonomous_only_against_every_rival() -> None:
    from types import SimpleNamespace

    from mmx_bench.report import drive as report
    from mmx_bench.report.tables import RunIndex

    def index(autonomy: dict[str, list[float]]) -> RunIndex:
        return RunIndex({(f"{n}@mixed", s): SimpleNamespace(data=SimpleNamespace(
            metrics={"autonomy_mean_mixed": a}, tags={}), info=None)
            for n, per in autonomy.items() for s, a in enumerate(per)})

    mmen, steady, noisy = [0.90, 0.91, 0.92], [0.80, 0.81, 0.82], [0.60, 0.95, 0.70]
    q = report.most_autonomous(index({"mmen": mmen, "baseline": steady}), ["mmen", "baseline"])
    assert q.verdict == "holds" and q.measured == pytest.approx(0.10)
    # a rival with a lower mean but seeds that overlap MMEN's: not resolved, and it is the one reported
    q = report.most_autonomous(index({"mmen": mmen, "baseline": steady, "netgated": noisy}),
                               ["mmen", "baseline", "netgated"])
    assert q.verdict == "not resolved" and "netgated (the closest rival)" in q.detail
    q = report.most_autonomous(index({"mmen": mmen, "baseline": [0.95, 0.96, 0.97]}), ["mmen", "baseline"])
    assert q.verdict == "contradicted"
    # the rival shown is the one that contradicts, not a noisy one whose interval reaches lower
    q = report.most_autonomous(index({"mmen": mmen, "baseline": [0.95, 0.96, 0.97], "netgated": noisy}),
                               ["mmen", "baseline", "netgated"])
    assert q.verdict == "contradicted" and "baseline (higher than MMEN)" in q.detail and q.high < 0


class _Path:
    """A Route's path and nothing else (what heading_error reads): points every PATH_DS along ``xy``."""

    def __init__(self, xy: list[tuple[float, float]]) -> None:
        self.ref_xy, self.n = xy, len(xy)
        self.head = [math.atan2(y1 - y0, x1 - x0) for (x0, y0), (x1, y1) in zip(xy, xy[1:] + xy[-1:], strict=True)]


def test_heading_error_wraps_angles_and_forgives_turning_in_early() -> None:
    straight = _Path([(i * PATH_DS, 0.0) for i in range(400)])
    for yaw, want in [(0.0, 0.0), (0.3, 0.3), (-0.3, 0.3), (2 * math.pi + 0.1, 0.1), (-2 * math.pi - 0.1, 0.1),
                      (math.pi, math.pi)]:
        assert heading_error(straight, 200, yaw) == pytest.approx(want, abs=1e-9), yaw
    # an L: along +x, then +y from the corner at index 200; just before the corner a truck already
    # turned onto the new leg is not off course (the path within 2 m ahead goes that way), far before it is
    ell = _Path([(i * PATH_DS, 0.0) for i in range(200)] + [(200 * PATH_DS, i * PATH_DS) for i in range(200)])
    before = 200 - int(0.5 / PATH_DS)
    assert heading_error(ell, before, math.pi / 2) < 0.1
    assert heading_error(ell, 200 - int(4.0 / PATH_DS), math.pi / 2) == pytest.approx(math.pi / 2, abs=1e-9)
