"""Corruptions beyond zeroing (docs/design.md section 8c): monotone severities, the same bytes for every
network, non-finite values read as no return, and RA / RRA as MultiCorrupt defines them."""

from __future__ import annotations

import csv
import itertools
import math
import os

import numpy as np
import pytest
import torch

from mmx_bench import evaluate
from mmx_bench.robust.corruptions import CORRUPTIONS, SCALES, SEVERITIES, Raw, Source, corrupt, corrupted, sensor
from mmx_bench.robust.run import robustness_metrics, robustness_networks


@pytest.fixture(scope="module")
def source(tiny_dataset) -> Source:
    return Source.of(tiny_dataset, "train")  # the split with the most frames: 70 on two maps


@pytest.fixture(scope="module")
def clean(source: Source) -> Raw:
    return source.read(np.arange(len(source.order)))


def as_read(x: Raw, which: str) -> torch.Tensor:
    """A sensor's values as the networks read them: cameras in [0, 1], a non-finite LiDAR value as 0."""
    if which == "camera":
        return x.cams.float() / 255.0
    return torch.nan_to_num(x.lidar, nan=0.0, posinf=0.0, neginf=0.0)


def loader(tiny_dataset, batch_size: int, split: str = "train"):
    from mmx_bench.data.batches import DriveDataset, batch_loader

    return batch_loader(DriveDataset(tiny_dataset, split), batch_size)


def test_every_corruption_has_one_function_and_five_increasing_levels() -> None:
    assert list(CORRUPTIONS) == list(SCALES) and len(SEVERITIES) == 5
    for name, (which, what, levels) in SCALES.items():
        assert which in ("camera", "lidar") and what and len(levels) == len(SEVERITIES), name
        assert all(a < b for a, b in itertools.pairwise(levels)), name
    assert {sensor(n) for n in CORRUPTIONS} == {"camera", "lidar"}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_severity_scale_is_monotone_and_touches_only_its_sensor(name: str, source: Source, clean: Raw) -> None:
    which = sensor(name)
    other = "lidar" if which == "camera" else "camera"
    change = []
    for s in SEVERITIES:
        x = corrupt(clean, name, s, source)
        assert x.cams.dtype == torch.uint8 and x.cams.shape == clean.cams.shape
        assert x.lidar.dtype == torch.float32 and x.lidar.shape == clean.lidar.shape
        assert torch.equal(as_read(x, other), as_read(clean, other)), f"{name} changed the {other}"
        change.append(float((as_read(x, which) - as_read(clean, which)).abs().mean()))
    assert change[0] > 0 and all(a < b for a, b in itertools.pairwise(change)), (name, change)


def same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The same values, NaN where the other has NaN."""
    return a.shape == b.shape and torch.allclose(a.float(), b.float(), rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_a_sample_is_corrupted_the_same_whatever_batch_it_is_in(name: str, tiny_dataset, source: Source) -> None:
    rows = np.array([5, 40, 0, 69, 12])
    alone = [corrupt(source.read(rows[i:i + 1]), name, 3, source) for i in range(len(rows))]
    together = corrupt(source.read(rows[::-1].copy()), name, 3, source)
    again = corrupt(source.read(rows), name, 3, Source.of(tiny_dataset, "train"))  # built anew, as another process
    for i in range(len(rows)):
        j = len(rows) - 1 - i
        assert same(alone[i].cams[0], together.cams[j]) and same(alone[i].lidar[0], together.lidar[j])
        assert same(alone[i].cams[0], again.cams[i]) and same(alone[i].lidar[0], again.lidar[i])


def test_the_draws_depend_on_the_dataset_split_and_sample_not_the_severity(source: Source, clean: Raw) -> None:
    x = Raw(clean.cams[:8], clean.lidar[:8], clean.index[:8])
    dropped = [(corrupt(x, "lidar_points", s, source).lidar == 0) & (x.lidar != 0) for s in SEVERITIES]
    for a, b in itertools.pairwise(dropped):
        assert bool((a <= b).all())  # each severity drops a superset of the points the one below drops
    other = Source("another-dataset", "train", source.max_range_m, np.zeros(8), np.arange(8.0), source.read)
    assert not torch.equal(corrupt(x, "lidar_points", 3, other).lidar, corrupt(x, "lidar_points", 3, source).lidar)
    noise1 = corrupt(x, "cam_noise", 1, source).cams.float() - x.cams.float()
    noise2 = corrupt(x, "cam_noise", 2, source).cams.float() - x.cams.float()
    assert float(torch.corrcoef(torch.stack([noise1.flatten(), noise2.flatten()]))[0, 1]) > 0.9  # the same noise


def test_a_stale_frame_comes_from_k_steps_earlier_on_the_same_map(tiny_dataset, source: Source, clean: Raw) -> None:
    from mmx_bench.data.format import open_dataset

    s = open_dataset(tiny_dataset).split("train")
    for sev in SEVERITIES:
        k = int(SCALES["cam_stale"][2][sev - 1])
        prev = source.earlier(clean.index, k)
        assert np.array_equal(s.map_id[prev], s.map_id[clean.index])
        since_start = np.array([np.sum((s.map_id == s.map_id[i]) & (s.time < s.time[i])) for i in clean.index])
        assert np.allclose(s.time[clean.index] - s.time[prev], 0.2 * np.minimum(k, since_start))
        assert torch.equal(corrupt(clean, "cam_stale", sev, source).cams, torch.from_numpy(s.cams[prev]))
        lidar = torch.from_numpy(s.lidar[prev].astype(np.float32))
        assert torch.equal(corrupt(clean, "lidar_stale", sev, source).lidar, lidar)


def test_bad_names_and_severities_are_refused_naming_the_value(source: Source, clean: Raw) -> None:
    with pytest.raises(ValueError, match=r"corruption 'fog'.*expected one of"):
        corrupt(clean, "fog", 1, source)
    with pytest.raises(ValueError, match=r"severity 6: expected one of \[1, 2, 3, 4, 5\]"):
        corrupt(clean, "cam_noise", 6, source)
    with pytest.raises(ValueError, match="max_range_m 0"):
        Source("fp", "test", 0, np.zeros(1), np.zeros(1), source.read)


def test_every_network_sees_the_same_corrupted_bytes(tiny_dataset, source: Source) -> None:
    """Two "networks" read the same corruption through the one evaluation loop, in batches of different
    sizes: every sample reaches both as the same bytes."""

    def recorder(seen: list):
        def fn(cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
            seen.extend(zip(cams.clone(), lidar.clone(), strict=True))
            return {"steer": torch.zeros(len(cams))}
        return fn

    for name in ("cam_occlusion", "lidar_spurious"):
        a, b = [], []
        pa = evaluate.predict(recorder(a), corrupted(loader(tiny_dataset, 64), name, 4, source), 0,
                              source.fingerprint, "train")
        pb = evaluate.predict(recorder(b), corrupted(loader(tiny_dataset, 7), name, 4, source), 0,
                              source.fingerprint, "train")
        assert np.array_equal(pa["index"], pb["index"]) and len(a) == len(b) == len(pa["index"])
        for (ca, la), (cb, lb) in zip(a, b, strict=True):
            assert torch.equal(ca, cb) and torch.equal(la, lb)
        clean = source.read(pa["index"])
        assert not torch.equal(torch.stack([c for c, _ in a]), clean.cams) or \
            not torch.equal(torch.stack([li for _, li in a]), clean.lidar)


@pytest.mark.parametrize("network", robustness_networks())
def test_a_nonfinite_patch_reads_as_no_return_for_every_network(network: str, tiny_dataset, source: Source) -> None:
    from mmx_bench.nets import create_network
    from mmx_bench.train.runtime import output_fn

    torch.manual_seed(0)
    fn = output_fn(create_network(network).eval())
    x = source.read(np.arange(4))
    dirty = corrupt(x, "lidar_nonfinite", 4, source)
    bad = ~torch.isfinite(dirty.lidar)
    zeroed = dirty.lidar.masked_fill(bad, 0.0)
    with torch.inference_mode():
        out, ref = fn(dirty.cams, dirty.lidar), fn(dirty.cams, zeroed)
    assert out["nonfinite"].tolist() == bad.flatten(1).sum(1).tolist() and int(bad.sum()) > 0
    assert torch.isfinite(out["steer"]).all() and torch.allclose(out["steer"], ref["steer"])
    if "route" in out:
        assert torch.equal(out["route"], ref["route"])


def test_robustness_metrics_name_every_corruption_severity_and_route(tiny_dataset) -> None:
    """The run's metrics, through the one evaluation loop, for a stand-in that routes by a rule: its
    MSE is the loop's and its shares are the routes it took."""
    from mmx_bench.nets.base import read_inputs

    test = Source.of(tiny_dataset, "test")

    def fn(cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        cams, lidar, nonfinite = read_inputs(cams, lidar)  # as every network reads them
        bright = cams.float().mean((1, 2, 3, 4)) > 150  # a washed-out picture: ask the LiDAR
        return {"steer": lidar[:, 0].mean((1, 2)), "route": torch.where(bright, 3, 1), "nonfinite": nonfinite}

    m = robustness_metrics(fn, loader(tiny_dataset, 8, "test"), test)
    keys = {"mse_clean"} | {f"mse_{c}_s{s}" for c in CORRUPTIONS for s in SEVERITIES}
    assert keys <= set(m) and all(math.isfinite(m[k]) for k in keys)
    assert m["nonfinite_clean"] == 0 and m["nonfinite_lidar_nonfinite_s5"] > m["nonfinite_lidar_nonfinite_s1"] > 0
    assert m["select_clean_lidar"] < m["select_cam_brightness_s5_lidar"]
    assert sum(m[f"select_cam_brightness_s3_{s}"] for s in ("left", "center", "right", "lidar")) == pytest.approx(1)


def test_a_limited_run_spreads_its_samples_over_the_split_and_refuses_none() -> None:
    from mmx_bench.robust.run import sample_rows

    assert sample_rows(80, None).tolist() == list(range(80)) == sample_rows(80, 500).tolist()
    rows = sample_rows(80, 16)
    assert len(rows) == 16 and rows[0] == 0 and rows[-1] == 79 and np.all(np.diff(rows) >= 4)
    with pytest.raises(ValueError, match="test_samples 0: expected 1 or more"):
        sample_rows(80, 0)


# --- the report, on runs made up here -----------------------------------------------------
def fake_index(mse_of):
    """Robustness runs of every measured network, seed 0 and 1, with metrics ``mse_of(network, key, seed)``."""
    from types import SimpleNamespace

    from mmx_bench.report.tables import RunIndex

    idx = RunIndex()
    for seed in (0, 1):
        for n in robustness_networks():
            m = {f"mse_{k}": mse_of(n, k, seed) for k in
                 ["clean", *(f"{c}_s{s}" for c in CORRUPTIONS for s in SEVERITIES)]}
            tags = {"mmx.network": n, "mmx.seed": str(seed), "mmx.robustness": "current",
                    "mlflow.source.git.commit": "abc123"}
            idx.runs[(n, seed)] = SimpleNamespace(data=SimpleNamespace(metrics=m, tags=tags), info=None)
    return idx


def made_up_mse(n: str, key: str, seed: int) -> float:
    """Clean MSE 0.1 (baseline) or 0.05 (others); corrupted, it grows 10% (baseline) or 30% per severity;
    seed 1 is 10% worse than seed 0 everywhere."""
    base, step = (0.1, 0.1) if n == "baseline" else (0.05, 0.3)
    sev = 0 if key == "clean" else int(key.rpartition("_s")[2])
    return base * (1 + step * sev) * (1.0 if seed == 0 else 1.1)


def test_ra_and_rra_follow_multicorrupt_with_one_over_mse_as_the_score() -> None:
    from mmx_bench.report import robustness as report

    idx = fake_index(made_up_mse)
    rows = {(r[0], r[1], r[2]): r for r in report.rows(idx, robustness_networks())}
    mean = lambda n, key: 0.5 * (made_up_mse(n, key, 0) + made_up_mse(n, key, 1))  # noqa: E731
    for s in SEVERITIES:
        r = rows[("mmen", "cam_noise", s)]
        assert r[3] == pytest.approx(mean("mmen", f"cam_noise_s{s}"))
        assert r[4] == pytest.approx(1 / (1 + 0.3 * s))  # clean / corrupted
        assert r[5] == pytest.approx(mean("baseline", f"cam_noise_s{s}") / r[3] - 1)
        assert rows[("baseline", "cam_noise", s)][5] == pytest.approx(0.0)
    assert report.ra_mean(idx, "mmen", "lidar_rings") == pytest.approx(np.mean([1 / (1 + 0.3 * s) for s in SEVERITIES]))
    want = sum(1 / (0.05 * (1 + 0.3 * s)) for s in SEVERITIES) / sum(1 / (0.1 * (1 + 0.1 * s)) for s in SEVERITIES) - 1
    assert report.rra(idx, "mmen", "lidar_rings") == pytest.approx(want)
    from types import SimpleNamespace

    from mmx_bench.report.commands import is_current
    from mmx_bench.robust.corruptions import digest

    keep = is_current("tiny", ("robustness",))
    def tagged(d: str) -> SimpleNamespace:
        return SimpleNamespace(data=SimpleNamespace(tags={"mmx.kind": "robustness", "mmx.robustness": d}))

    assert keep(tagged(digest())) and not keep(tagged("older"))


def test_the_table_has_every_row_and_names_a_missing_network(tmp_path, monkeypatch) -> None:
    from mmx_bench.report import robustness as report
    from mmx_bench.report.tables import IncompleteTable

    monkeypatch.setattr(report, "figure", lambda idx, out, networks: [])  # the figure logs to MLflow
    idx, networks = fake_index(made_up_mse), robustness_networks()
    report.robustness_table(idx, tmp_path, "tiny", "fp")
    with open(tmp_path / "robustness.csv") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == report.COLUMNS == ["network", "corruption", "severity", "mse", "ra", "rra"]
    assert {(r["network"], r["corruption"], r["severity"]) for r in table} == {
        (n, c, str(s)) for n in robustness_networks() for c in CORRUPTIONS for s in SEVERITIES}
    assert len(table) == len(robustness_networks()) * len(CORRUPTIONS) * len(SEVERITIES)
    md = (tmp_path / "robustness.md").read_text()
    ra = {n: np.mean([1 / (1 + (0.1 if n == "baseline" else 0.3) * s) for s in SEVERITIES]) for n in networks}
    assert "| lidar_rings | lidar | " + " | ".join(f"{ra[n]:.3f}" for n in networks) + " |" in md
    assert "| clean MSE |  | " + " | ".join("0.1050" if n == "baseline" else "0.0525" for n in networks) in md
    assert "By mRA over every corruption, most robust first: baseline" in md
    assert "| **mRA** (camera) |  | " + " | ".join(f"**{ra[n]:.3f}**" for n in networks) + " |" in md
    assert "| cam_noise | camera | - | - | - | - | - | - |" in md  # MMEN's runs logged no routes here
    del idx.runs[("netgated", 0)], idx.runs[("netgated", 1)]
    with pytest.raises(IncompleteTable, match="netgated"):
        report.robustness_table(idx, tmp_path, "tiny", "fp")
    assert "**Incomplete:** no finished robustness run for netgated." in (tmp_path / "robustness.md").read_text()


@pytest.mark.slow
def test_the_command_tables_the_present_runs_from_mlflow(tiny_dataset, tmp_path, monkeypatch) -> None:
    """``mmx-bench robustness`` on a store of its own: the runs of the present corruptions only, the figure
    logged beside MMEN's run, the routes of MMEN in the page."""
    from mmx_bench import cli, tracking
    from mmx_bench.data.format import open_dataset
    from mmx_bench.robust.corruptions import digest

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MMX_RESULTS_DIR", str(tmp_path / "results"))
    fp, tag = open_dataset(tiny_dataset).fingerprint, f"tiny-{os.path.basename(tiny_dataset)}"
    for n in robustness_networks():
        m = {f"mse_{k}": made_up_mse(n, k, 0) for k in ["clean", *(f"{c}_s{s}" for c in CORRUPTIONS
                                                                   for s in SEVERITIES)]}
        if n == "mmen":
            m |= {f"select_{c}_s{s}_{x}": 0.25 for c in CORRUPTIONS for s in SEVERITIES
                  for x in ("left", "center", "right", "lidar")}
            m |= {f"select_clean_{x}": v for x, v in zip(("left", "center", "right", "lidar"), (0, 0.1, 0, 0.9),
                                                           strict=True)}
        run_digest = "older" if n == "lidar_gating" else digest()  # made with other corruptions: not read
        tracking.log_finished_run("mmx-tiny", f"robustness {n}", tracking.run_tags("robustness", "-", n, tag, 0, fp)
                                  | {"mmx.robustness": run_digest}, {}, m, uri=uri)
    rc = cli.main(["robustness", "--profile", "tiny", "--data", str(tiny_dataset)])
    assert rc == 2  # incomplete: lidar_gating has no run of the present corruptions
    out = tmp_path / "results" / tag
    with open(out / "robustness.csv") as f:
        table = list(csv.DictReader(f))
    assert all(r["mse"] == "" for r in table if r["network"] == "lidar_gating")
    mmen = next(r for r in table if r["network"] == "mmen" and r["corruption"] == "cam_blur" and r["severity"] == "2")
    assert float(mmen["mse"]) == pytest.approx(made_up_mse("mmen", "cam_blur_s2", 0), rel=1e-5)
    md = (out / "robustness.md").read_text()
    assert "MMEN's routes" in md and "| cam_noise | camera | 0 / 10 / 0 / 90 | 25 / 25 / 25 / 25 |" in md
    assert (out / "figures" / "robustness.png").stat().st_size > 10_000
    c = tracking.client(uri)
    run = tracking.find_runs(c, "mmx-tiny", "tags.`mmx.network` = 'mmen'")[0]
    assert "figures" in {a.path for a in c.list_artifacts(run.info.run_id)}


@pytest.mark.slow
def test_robustness_net_logs_one_run_of_a_trained_network_under_its_profile_tag(tiny_dataset, tmp_path,
                                                                              monkeypatch) -> None:
    """The command's own path, on a user's dataset folder (``--data``): the checkpoint the matrix left, one
    run tagged with the profile tag the tables read, its metrics, the target file."""
    import json

    from mmx_bench import tracking
    from mmx_bench.config import load_stage, profile_tag
    from mmx_bench.data.format import open_dataset
    from mmx_bench.robust.corruptions import digest
    from mmx_bench.robust.run import robustness_network
    from mmx_bench.train import checkpoints

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MMX_RUNS_DIR", str(tmp_path / "runs"))
    fp, tag = open_dataset(tiny_dataset).fingerprint, profile_tag("tiny", tiny_dataset)
    torch.manual_seed(0)
    net = checkpoints.build_net(load_stage("lidar_only"))  # stands in for the trained network
    checkpoints.save_final(checkpoints.stage_paths(tag, 0).final("lidar_only"), net,
                           {"dataset": fp, "arch": checkpoints.arch_id(net), "network": "lidar_only"})
    out = robustness_network("lidar_only", "tiny", 0, tiny_dataset, test_samples=6)
    run = tracking.client(uri).get_run(json.loads(out.read_text())["run"])
    t, m = run.data.tags, run.data.metrics
    assert (t["mmx.kind"], t["mmx.profile"], t["mmx.dataset"], t["mmx.robustness"]) == ("robustness", tag, fp, digest())
    assert m["test_samples"] == 6 and {f"mse_{c}_s{s}" for c in CORRUPTIONS for s in SEVERITIES} <= set(m)
    # LiDAR only does not read the cameras: under a camera corruption it answers exactly as on clean inputs
    assert all(m[f"mse_{c}_s{s}"] == m["mse_clean"] for c in CORRUPTIONS if sensor(c) == "camera" for s in SEVERITIES)
    assert all(m[f"mse_{c}_s5"] != m["mse_clean"] for c in CORRUPTIONS if sensor(c) == "lidar")
