"""The dataset format, validation, the DataModule, balanced sampling and masks."""

from __future__ import annotations

import json
import pickle
import shutil
import warnings
from pathlib import Path

import conftest_data
import numpy as np
import pytest
import torch
from conftest_data import TINY

from mmx_bench import sensors
from mmx_bench.cli import main as cli_main
from mmx_bench.data.batches import BalancedSampler, DriveDataset, balanced_indices
from mmx_bench.data.bins import PAPER_BIN_PERCENT, STEER_BINS, distance_from_paper, steer_bin
from mmx_bench.data.format import FIELDS, FORMAT_VERSION, DatasetError, open_dataset, write_dataset
from mmx_bench.data.module import DriveDataModule
from mmx_bench.data.validate import validate_dataset
from mmx_bench.sim.generate import simulate_dataset

GEOM = {"max_range_m": 30.0}

tiny_dataset = conftest_data.tiny_dataset  # the session fixture (tests/conftest_data.py)


def _arrays(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "cams": rng.integers(0, 256, (n, *sensors.CAMS_SHAPE), dtype=np.uint8),
        "lidar": rng.uniform(0, 1, (n, *sensors.LIDAR_SHAPE)).astype(np.float16),
        "steer": rng.uniform(-1, 1, n).astype(np.float32),
        "map_id": np.zeros(n, dtype=np.int32),
        "pose": rng.normal(size=(n, 3)).astype(np.float32),
        "time": np.arange(n, dtype=np.float64) / 5,
    }


@pytest.fixture
def small(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    return write_dataset(tmp_path / "ds", {"train": _arrays(6, rng), "test": _arrays(3, rng)}, GEOM, {"note": "x"})


# --- format ---------------------------------------------------------------------------
def test_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    arrays = {"train": _arrays(5, rng), "val": _arrays(2, rng), "test": _arrays(3, rng)}
    path = write_dataset(tmp_path / "ds", arrays, GEOM, {"importer": "test"})
    ds = validate_dataset(path)
    assert ds.max_range_m == 30.0 and ds.manifest["importer"] == "test"
    assert ds.manifest["format_version"] == FORMAT_VERSION and len(ds.fingerprint) == 64
    for split, fields in arrays.items():
        sp = ds.split(split)
        assert len(sp) == len(fields["steer"])
        for f, v in fields.items():
            got = getattr(sp, f)
            assert isinstance(got, np.memmap) and got.dtype == FIELDS[f][0]
            np.testing.assert_array_equal(got, v)
    # same content, same fingerprint and manifest bytes; other content, other fingerprint
    again = write_dataset(tmp_path / "again", arrays, GEOM, {"importer": "test"})
    assert (again / "manifest.json").read_bytes() == (path / "manifest.json").read_bytes()
    arrays["train"]["steer"][0] = 0.5
    assert open_dataset(write_dataset(tmp_path / "other", arrays, GEOM)).fingerprint != ds.fingerprint


def test_write_refuses_bad_input(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    a = _arrays(2, rng)
    with pytest.raises(DatasetError, match=r"splits.train: missing field\(s\) \['time'\]"):
        write_dataset(tmp_path / "x", {"train": {k: v for k, v in a.items() if k != "time"}}, GEOM)
    with pytest.raises(DatasetError, match=r"splits.train.lidar: shape \[2, 2, 16, 449\]"):
        write_dataset(tmp_path / "x", {"train": {**a, "lidar": a["lidar"][..., 1:]}}, GEOM)
    with pytest.raises(DatasetError, match="unknown split 'dev'"):
        write_dataset(tmp_path / "x", {"dev": a}, GEOM)
    with pytest.raises(DatasetError, match="max_range_m"):
        write_dataset(tmp_path / "x", {"train": a}, {})
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob(".x.tmp-*"))


def test_write_is_atomic_and_refuses_to_overwrite(small: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(DatasetError, match="already exists"):
        write_dataset(small, {"train": _arrays(1, rng)}, GEOM)
    old = open_dataset(small).fingerprint
    new = write_dataset(small, {"train": _arrays(1, rng)}, GEOM, overwrite=True)
    assert open_dataset(new).fingerprint != old and len(open_dataset(new).split("train")) == 1
    # a failure half way leaves nothing under the final name and no temporary folder
    bad = _arrays(2, rng)
    bad["steer"] = np.array(["a", "b"])  # not castable to float32
    with pytest.raises(ValueError):
        write_dataset(tmp_path / "half", {"train": bad}, GEOM)
    assert not (tmp_path / "half").exists() and not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


# --- every validation fault: one line naming the file and the field ---------------------------
def _edit_manifest(path: Path, fn) -> None:
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


def _overwrite_npy(path: Path, arr: np.ndarray) -> None:
    np.save(path, arr)


def _rewrite(small: Path, field: str, fn) -> None:
    arr = np.array(np.load(small / "train" / f"{field}.npy"))
    _overwrite_npy(small / "train" / f"{field}.npy", fn(arr))


FAULTS = {
    "missing file": (lambda p: (p / "train/lidar.npy").unlink(), r"train/lidar.npy: missing file.*'lidar'"),
    "missing manifest": (lambda p: (p / "manifest.json").unlink(), r"manifest.json: missing file"),
    "bad json": (lambda p: (p / "manifest.json").write_text("{"), r"manifest.json: not valid JSON"),
    "unknown version": (lambda p: _edit_manifest(p, lambda m: m.update(format_version=99)),
                        r"manifest.json: field 'format_version' is 99, unknown"),
    "no max range": (lambda p: _edit_manifest(p, lambda m: m["geometry"].pop("max_range_m")),
                     r"manifest.json: field 'geometry.max_range_m'"),
    "wrong shape": (lambda p: _rewrite(p, "pose", lambda a: a[:, :2]),
                    r"train/pose.npy: field 'pose' has shape \[6, 2\], expected \[6, 3\]"),
    "wrong dtype": (lambda p: _rewrite(p, "steer", lambda a: a.astype(np.float64)),
                    r"train/steer.npy: field 'steer' has dtype float64, expected float32"),
    "nan": (lambda p: _rewrite(p, "lidar", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 7, np.nan, a)
                               .astype(np.float16)), r"train/lidar.npy: field 'lidar' has NaN or inf \(sample 0\)"),
    "inf": (lambda p: _rewrite(p, "pose", lambda a: np.where(a > 1e9, 0, a) + np.r_[0, 0, 0, 0, np.inf, 0][:, None]
                               .astype(np.float32)), r"train/pose.npy: field 'pose' has NaN or inf \(sample 4\)"),
    "out of range": (lambda p: _rewrite(p, "steer", lambda a: np.r_[a[:2], np.float32(1.5), a[3:]]),
                     r"train/steer.npy: field 'steer' has values outside \[-1.0, 1.0\] \(sample 2"),
    "changed content": (lambda p: _rewrite(p, "map_id", lambda a: a + 1),
                        r"train/map_id.npy: field 'map_id' content hash differs"),
    "fingerprint": (lambda p: _edit_manifest(p, lambda m: m.update(fingerprint="0" * 64)),
                    r"manifest.json: field 'fingerprint' is 000000000000"),
    "not a npy": (lambda p: (p / "test/cams.npy").write_bytes(b"junk"), r"test/cams.npy: not a readable .npy"),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_validation_explains_each_fault_in_one_line(small: Path, fault: str) -> None:
    damage, message = FAULTS[fault]
    validate_dataset(small)  # fine before
    damage(small)
    with pytest.raises(DatasetError, match=message) as e:
        validate_dataset(small)
    assert "\n" not in str(e.value) and str(small) in str(e.value)


def test_validate_cli_reports_ok_and_faults(small: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli_main(["data", "validate", str(small)]) == 0
    assert capsys.readouterr().out.startswith(f"ok: {small}")
    (small / "train/steer.npy").unlink()
    assert cli_main(["data", "validate", str(small)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mmx-bench: error: ") and "train/steer.npy: missing file" in err and "\n" not in err


# --- simulator output ---------------------------------------------------------------------
def test_simulated_dataset_is_valid(tiny_dataset: Path) -> None:
    ds = validate_dataset(tiny_dataset)
    assert {s: len(ds.split(s)) for s in ds.splits} == {"train": TINY.train, "val": TINY.val, "test": TINY.test}
    maps = {s: set(np.unique(ds.split(s).map_id).tolist()) for s in ds.splits}
    assert not (maps["train"] & maps["val"]) and not (maps["train"] & maps["test"]) and not (maps["val"] & maps["test"])
    lidar = np.asarray(ds.split("train").lidar, dtype=np.float32)
    assert 0.0 < (lidar[:, 0] == 0).mean() < 0.5  # some no-returns, mostly returns
    assert ((lidar[:, 0] == 0) == (lidar[:, 1] == 0)).all()  # no return = 0 in both channels


def test_simulate_returns_existing_same_settings_and_refuses_others(tiny_dataset: Path) -> None:
    before = (tiny_dataset / "manifest.json").stat().st_mtime_ns
    assert simulate_dataset(tiny_dataset, TINY, workers=1, progress=False) == tiny_dataset
    assert (tiny_dataset / "manifest.json").stat().st_mtime_ns == before  # not rewritten
    other = type(TINY)(**{**TINY.__dict__, "seed": TINY.seed + 1})
    with pytest.raises(DatasetError, match=r"other settings.*overwrite"):
        simulate_dataset(tiny_dataset, other, workers=1, progress=False)


# The simulator's defaults make round 5's data (docs/calibration.md). A new SimConfig field must keep these
# bytes at its default; a new round of data changes them on purpose, and this constant with it.
ROUND_5_TINY_FINGERPRINT = "57a407e0e0b6c5a7c1cae78eaf89e07cbe62e076c6eb6f4708c257c3a16a30d3"


def test_the_defaults_make_round_5_bytes(tiny_dataset: Path) -> None:
    assert open_dataset(tiny_dataset).fingerprint == ROUND_5_TINY_FINGERPRINT


def test_show_writes_montage_and_histogram(tiny_dataset: Path, tmp_path: Path) -> None:
    assert cli_main(["data", "show", str(tiny_dataset), "--out", str(tmp_path), "--frames", "3"]) == 0
    for name in ("montage_test.png", "steering_histogram.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- steering bins and balanced sampling -----------------------------------------------------
def test_steer_bins_edges() -> None:
    y = np.array([-1.0, -0.67, -0.34, -0.33, -1e-3, -1e-7, 0.0, 1e-7, 1e-3, 0.33, 0.34, 0.67, 0.68, 1.0])
    assert steer_bin(y).tolist() == [0, 1, 1, 2, 2, 3, 3, 3, 4, 4, 5, 5, 6, 6]
    assert len(STEER_BINS) == 7


def test_balanced_indices_k_per_bin_and_deterministic() -> None:
    values, p = [-0.9, -0.5, -0.1, 0.0, 0.1, 0.5, 0.9], [0.05, 0.05, 0.1, 0.5, 0.1, 0.1, 0.1]
    steer = np.random.default_rng(0).choice(values, 500, p=p)
    idx = balanced_indices(steer, 40, seed=3, epoch=0)
    assert np.bincount(steer_bin(steer[idx]), minlength=7).tolist() == [40] * 7
    assert np.array_equal(idx, balanced_indices(steer, 40, seed=3, epoch=0))
    assert not np.array_equal(idx, balanced_indices(steer, 40, seed=3, epoch=1))
    assert not np.array_equal(idx, balanced_indices(steer, 40, seed=4, epoch=0))


def test_empty_bin_is_skipped_with_a_warning() -> None:
    steer = np.array([0.0, 0.0, 0.5, -0.5], dtype=np.float32)
    with pytest.warns(UserWarning, match=r"bin \(0.67, 1\] is empty"):
        idx = balanced_indices(steer, 10, 0, 0)
    assert len(idx) == 30


def test_sampler_splits_the_draw_across_ranks() -> None:
    steer = np.linspace(-1, 1, 301).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ranks = [BalancedSampler(steer, 5, seed=1, num_replicas=2, rank=r) for r in (0, 1)]
    for s in ranks:
        s.set_epoch(2)
    shares = [list(s) for s in ranks]
    assert len(shares[0]) == len(shares[1]) == len(ranks[0]) == 18  # 35 draws padded to 36
    drawn = balanced_indices(steer, 5, 1, 2)
    padded = [*drawn.tolist(), int(drawn[0])]  # wrapped around to an even share
    assert shares[0] == padded[0::2] and shares[1] == padded[1::2]
    single = BalancedSampler(steer, 5, seed=1)
    single.set_epoch(2)
    assert list(single) == drawn.tolist()


# --- DataModule and batches -----------------------------------------------------------------
def test_batched_read_keeps_order_and_types(tiny_dataset: Path) -> None:
    data = DriveDataset(tiny_dataset, "train")
    idx = [9, 3, 3, 0, 50]
    b = data.__getitems__(idx)
    assert b["cams"].shape == (len(idx), *sensors.CAMS_SHAPE) and b["index"].tolist() == idx
    items = [{k: v[j] for k, v in b.items()} for j in range(len(idx))]
    sp = open_dataset(tiny_dataset).split("train")
    for i, it in zip(idx, items, strict=True):
        assert it["cams"].dtype == torch.uint8 and it["cams"].shape == sensors.CAMS_SHAPE
        assert it["lidar"].dtype == torch.float32 and it["lidar"].shape == sensors.LIDAR_SHAPE
        assert it["steer"].dtype == torch.float32 and it["steer"].shape == ()
        assert int(it["index"]) == i and it["index"].dtype == torch.int64
        assert torch.equal(it["cams"], torch.from_numpy(np.array(sp.cams[i])))
        assert float(it["steer"]) == float(sp.steer[i])
    clone = pickle.loads(pickle.dumps(data))  # what DataLoader workers get: no arrays inside
    assert clone._split is None and len(pickle.dumps(data)) < 10_000
    assert torch.equal(clone[9]["lidar"], items[0]["lidar"])
    with pytest.raises(IndexError):
        data.__getitems__([len(data)])


def test_datamodule_loaders(tiny_dataset: Path) -> None:
    dm = DriveDataModule(tiny_dataset, batch_size=8, samples_per_bin=4, seed=0, eval_batch_size=16)
    assert dm.fingerprint == open_dataset(tiny_dataset).fingerprint and dm.dataset.path == tiny_dataset
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a tiny dataset may miss a bin
        loader = dm.train_dataloader()
        batch = next(iter(loader))
        first = [b["index"] for b in loader]
        loader.sampler.set_epoch(1)
        second = [b["index"] for b in loader]
    assert batch["cams"].shape == (8, *sensors.CAMS_SHAPE) and batch["cams"].dtype == torch.uint8
    assert batch["lidar"].shape == (8, *sensors.LIDAR_SHAPE) and batch["steer"].shape == (8,)
    assert not torch.equal(torch.cat(first), torch.cat(second))  # a new draw per epoch
    test_idx = torch.cat([b["index"] for b in dm.test_dataloader()])
    assert test_idx.tolist() == list(range(TINY.test))  # sequential, every sample
    assert len(torch.cat([b["index"] for b in dm.val_dataloader()])) == TINY.val


# --- the failure masks on real batches (sensors.apply_failure is the one masking function) --------------
def test_failure_masks_on_a_batch(tiny_dataset: Path) -> None:
    dm = DriveDataModule(tiny_dataset, batch_size=8, samples_per_bin=4, seed=0)
    batch = next(iter(dm.test_dataloader()))
    cams, lidar, index = batch["cams"], batch["lidar"], batch["index"]
    b = len(index)
    choice = sensors.eval_camera_choice(dm.fingerprint, "test", index)
    assert torch.equal(choice, sensors.eval_camera_choice(dm.fingerprint, "test", index))  # deterministic
    assert torch.equal(choice[3:5], sensors.eval_camera_choice(dm.fingerprint, "test", index[3:5]))
    for case in range(6):
        c, li = sensors.apply_failure(cams, lidar, torch.full((b,), case), choice)
        lidar_off = {2: (0, 450), 3: (0, 150), 4: (150, 300), 5: (300, 450)}.get(case)
        if lidar_off:
            lo, hi = lidar_off
            assert (li[..., lo:hi] == 0).all() and torch.equal(li[..., :lo], lidar[..., :lo])
            assert torch.equal(li[..., hi:], lidar[..., hi:]) and torch.equal(c, cams)
        else:
            assert torch.equal(li, lidar)
        if case == 1:
            for j in range(b):
                for cam in range(3):
                    if int(choice[j]) == cam:
                        assert (c[j, cam] == 0).all()
                    else:
                        assert torch.equal(c[j, cam], cams[j, cam])
        elif case == 0:
            assert torch.equal(c, cams)


def test_copy_of_dataset_elsewhere_keeps_fingerprint(tiny_dataset: Path, tmp_path: Path) -> None:
    copy = Path(shutil.copytree(tiny_dataset, tmp_path / "copy", ignore=shutil.ignore_patterns("figures")))
    assert validate_dataset(copy).fingerprint == open_dataset(tiny_dataset).fingerprint


def test_a_file_given_as_the_dataset_folder_is_named_as_a_file(tmp_path) -> None:
    (tmp_path / "ds.npy").write_bytes(b"x")
    with pytest.raises(DatasetError, match="is a file, expected a dataset folder"):
        open_dataset(tmp_path / "ds.npy")
    with pytest.raises(DatasetError, match="no such directory"):
        open_dataset(tmp_path / "nope")


def test_a_shape_in_the_manifest_that_differs_from_its_file_is_noticed(small: Path, tmp_path: Path) -> None:
    import json
    import shutil

    ds = tmp_path / "shape_copy"
    shutil.copytree(small, ds)
    m = json.loads((ds / "manifest.json").read_text())
    m["splits"]["train"]["files"]["steer"]["shape"] = [7]
    (ds / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"splits\.train\.files\.steer\.shape' is \[7\]"):
        open_dataset(ds)


def test_distance_from_the_papers_histogram() -> None:
    # one value inside each bin, repeated in the paper's proportions (per mille): total variation 0
    inside = [-0.8, -0.5, -0.1, 0.0, 0.1, 0.5, 0.8]
    assert steer_bin(np.array(inside)).tolist() == list(range(7))
    steer = np.repeat(inside, [round(10 * p) for p in PAPER_BIN_PERCENT])
    assert distance_from_paper(steer) == pytest.approx(0.0, abs=1e-3)
    # everything straight: the distance is the share the paper has elsewhere
    paper_zero = PAPER_BIN_PERCENT[3] / sum(PAPER_BIN_PERCENT)
    assert distance_from_paper(np.zeros(100)) == pytest.approx(1 - paper_zero)
