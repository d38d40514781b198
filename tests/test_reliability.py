"""Refusals and atomic writes: stale checkpoints, missing table cells, bad tracking URIs, disk full."""

import errno
import os

import pytest
import torch

from mmx_bench import io as mio
from mmx_bench import tracking
from mmx_bench.config import load_stage
from mmx_bench.report import tables
from mmx_bench.train import checkpoints
from mmx_bench.train.progress import FaultInjection


def test_checkpoint_from_another_dataset_or_network_version_is_refused(tmp_path) -> None:
    net = checkpoints.build_net(load_stage("lidar_only"))
    path = tmp_path / "lidar_only.pt"
    checkpoints.save_final(path, net, {"dataset": "fpA", "arch": checkpoints.arch_id(net), "network": "lidar_only"})
    assert checkpoints.load_final(path, "fpA", net)["meta"]["dataset"] == "fpA"
    with pytest.raises(checkpoints.StageError, match="made from dataset fpA, this run uses fpB"):
        checkpoints.load_final(path, "fpB", net)
    other = checkpoints.build_net(load_stage("single_camera"))
    with pytest.raises(checkpoints.StageError, match="made by another version of network 'lidar_only'"):
        checkpoints.load_final(path, "fpA", other)
    with pytest.raises(checkpoints.StageError, match="missing; run its stage first"):
        checkpoints.load_final(tmp_path / "nope.pt", "fpA")


def test_disk_full_while_writing_keeps_the_previous_file(tmp_path, monkeypatch) -> None:
    path = tmp_path / "s3.pt"
    mio.atomic_write_bytes(path, b"previous checkpoint")

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        mio.atomic_write_bytes(path, b"x" * 1000)
    assert path.read_bytes() == b"previous checkpoint"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s3.pt"]  # no temp file left behind


def test_table_with_missing_cells_is_marked_and_fails(tmp_path) -> None:
    idx = tables.RunIndex()
    with pytest.raises(tables.IncompleteTable, match=r"table2: 24 without a finished run: .*mmen/case1"):
        tables.table2(idx, tmp_path, "tiny", "fp")
    assert "**Incomplete:**" in (tmp_path / "table2.md").read_text()
    assert "nan" not in (tmp_path / "table2.csv").read_text()


@pytest.mark.parametrize(("uri", "msg"), [
    ("http://127.0.0.1:9", "unreachable"),
    ("file:///tmp/mlruns", "a file store"),
    ("./mlruns", "a file store"),
    ("sqlite:////nonexistent-dir/mlflow.db", "does not exist or is not writable"),
])
def test_unusable_tracking_uris_are_refused(uri: str, msg: str) -> None:
    with pytest.raises(tracking.TrackingError, match=msg):
        tracking.check_tracking_uri(uri, timeout_s=2)


def test_fault_injection_spec_is_checked() -> None:
    assert FaultInjection("kill@3").step == 3
    with pytest.raises(ValueError, match="expected kill@STEP or raise@STEP"):
        FaultInjection("boom")


def test_frozen_parts_stay_frozen_through_fit(tiny_dataset) -> None:
    """s13's G^L: no gradient, and BatchNorm in eval mode (running statistics unchanged)."""
    import lightning as L

    from mmx_bench.data.format import open_dataset
    from mmx_bench.data.module import DriveDataModule
    from mmx_bench.train.modules import StageModule

    cfg = load_stage("s13")
    net = checkpoints.build_net(cfg)
    before = {k: v.clone() for k, v in net.lidar_gate.state_dict().items()}
    expert_before = net.lidar_expert.state_dict()["body.1.running_mean"].clone()
    fp = open_dataset(tiny_dataset).fingerprint
    module = StageModule(net, cfg, seed=0, fingerprint=fp)
    seen = []

    class Probe(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            seen.append((pl_module.net.lidar_gate.training, pl_module.net.lidar_expert.training))

    dm = DriveDataModule(tiny_dataset, batch_size=8, samples_per_bin=4, seed=0, eval_batch_size=32)
    L.Trainer(max_epochs=2, logger=False, enable_checkpointing=False, enable_progress_bar=False,
              enable_model_summary=False, num_sanity_val_steps=0, callbacks=[Probe()]).fit(module, datamodule=dm)
    assert seen and all(gate is False and expert is True for gate, expert in seen)
    after = net.lidar_gate.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # weights and BatchNorm statistics
    assert not torch.equal(expert_before, net.lidar_expert.state_dict()["body.1.running_mean"])  # the expert trains


def test_frozen_bn_keeps_the_batchnorm_statistics_while_the_weights_train(tiny_dataset) -> None:
    """frozen_bn (diagnosis s3_bn): the BatchNorm layers under it normalise with the statistics they came with."""
    import dataclasses

    import lightning as L

    from mmx_bench.data.format import open_dataset
    from mmx_bench.data.module import DriveDataModule
    from mmx_bench.train.modules import StageModule

    cfg = dataclasses.replace(load_stage("s13"), frozen_bn=["lidar_expert"])
    net = checkpoints.build_net(cfg)
    before = {k: v.clone() for k, v in net.lidar_expert.state_dict().items()}
    module = StageModule(net, cfg, seed=0, fingerprint=open_dataset(tiny_dataset).fingerprint)
    dm = DriveDataModule(tiny_dataset, batch_size=8, samples_per_bin=4, seed=0, eval_batch_size=32)
    L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
              enable_model_summary=False, num_sanity_val_steps=0).fit(module, datamodule=dm)
    after = net.lidar_expert.state_dict()
    stats = [k for k in before if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert stats and all(torch.equal(before[k], after[k]) for k in stats)
    assert not torch.equal(before["body.0.weight"], after["body.0.weight"])  # the conv weights still train
    assert not torch.equal(before["body.1.weight"], after["body.1.weight"])  # and BatchNorm's scale


def test_written_files_get_the_users_usual_mode(tmp_path, monkeypatch) -> None:
    from mmx_bench import io as mio

    monkeypatch.setattr(mio, "_UMASK", 0o027)  # the umask read when the suite started
    mio.atomic_write_text(tmp_path / "t.md", "x")
    assert (tmp_path / "t.md").stat().st_mode & 0o777 == 0o640  # not mkstemp's 0600


def test_a_table_writes_all_its_files_or_none(tmp_path, monkeypatch) -> None:
    from mmx_bench import io as mio

    mio.write_all({tmp_path / "t.csv": "old csv", tmp_path / "t.md": "old md"})
    real = os.fsync
    calls = []

    def second_fails(fd: int) -> None:
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", second_fails)
    with pytest.raises(OSError):
        mio.write_all({tmp_path / "t.csv": "new csv", tmp_path / "t.md": "new md"})
    assert (tmp_path / "t.csv").read_text() == "old csv" and (tmp_path / "t.md").read_text() == "old md"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.md"]


def test_a_corrupt_or_directory_sqlite_store_is_refused_in_one_line(tmp_path) -> None:
    from mmx_bench.tracking import TrackingError, check_tracking_uri

    (tmp_path / "bad.db").write_bytes(b"not a database at all")
    (tmp_path / "dir.db").mkdir()
    with pytest.raises(TrackingError, match=r"bad\.db is not an SQLite database"):
        check_tracking_uri(f"sqlite:///{tmp_path}/bad.db")
    with pytest.raises(TrackingError, match=r"dir\.db is a directory"):
        check_tracking_uri(f"sqlite:///{tmp_path}/dir.db")
    assert check_tracking_uri(f"sqlite:///{tmp_path}/new.db")  # a new store is created on first use


def test_an_unwritable_results_folder_is_refused_in_one_line(tmp_path) -> None:
    from mmx_bench.config import ConfigError
    from mmx_bench.report.commands import check_writable

    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match=r"results folder .*file/tiny: cannot be written"):
        check_writable(tmp_path / "file" / "tiny")  # under a file: no folder can be made
    check_writable(tmp_path / "ok" / "tiny")
    assert (tmp_path / "ok" / "tiny").is_dir() and not list((tmp_path / "ok" / "tiny").iterdir())


def test_a_resumed_stage_counts_the_time_of_its_earlier_attempt(tmp_path, monkeypatch) -> None:
    import time

    from mmx_bench.train.progress import StageClock

    now = [1000.0]
    monkeypatch.setattr(time, "time", lambda: now[0])
    first = StageClock(tmp_path, resumes=False)
    now[0] += 300.0  # three epochs, each saved with its checkpoint; then the process is killed
    first.save()
    now[0] += 50.0  # lost: the epoch it was in is trained again from the checkpoint
    second = StageClock(tmp_path, resumes=True)
    now[0] += 120.0
    assert second.elapsed() == pytest.approx(420.0)  # 300 s up to the checkpoint + this attempt's 120 s
    assert StageClock(tmp_path, resumes=False).elapsed() == 0.0  # a fresh start does not inherit the old time
    (tmp_path / "elapsed_s").unlink()
    assert StageClock(tmp_path, resumes=True).prior == 0.0  # killed before its first epoch ended
