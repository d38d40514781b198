"""What a run tells the MLflow UI: its Source, its Dataset input and its description."""

from pathlib import Path

from mmx_bench import tracking
from mmx_bench.config import load_stage, stage_description
from mmx_bench.data.format import Dataset


def test_a_run_names_its_source_and_its_dataset_input(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    data = tmp_path / "cpu-probe"
    fp = "0123456789abcdef" * 4  # 64 characters, like a dataset's fingerprint
    tags = tracking.run_tags("drive", "s3", "mmen", "tiny", 0, fp)
    ds = Dataset(data, {"fingerprint": fp, "splits": {"train": {"n": 10}, "val": {"n": 2}, "test": {"n": 3}}})
    rid = tracking.log_finished_run("mmx-test", "drive mmen", tags, uri=uri, dataset=ds)
    run = tracking.client(uri).get_run(rid)
    assert run.data.tags["mlflow.source.name"] == "mmx-bench drive-net"
    assert run.data.tags["mlflow.source.type"] == "LOCAL"
    (inp,) = run.inputs.dataset_inputs
    assert (inp.dataset.name, inp.dataset.digest, inp.dataset.source_type) == ("cpu-probe", fp[:36], "local")
    assert data.resolve().as_uri() in inp.dataset.source and '"test": 3' in inp.dataset.profile
    assert {t.key: t.value for t in inp.tags} == {"mlflow.data.context": "test"}


def test_a_dataset_input_that_lost_the_insert_race_is_linked_on_a_second_try(tmp_path: Path) -> None:
    """Two stages that start at once on new data both insert its dataset row; MLflow refuses the second
    with the table's unique key (``make -j2 smoke`` on a fast machine). The loser's run still gets its input."""
    import pytest
    from mlflow.exceptions import MlflowException

    c = tracking.client(f"sqlite:///{tmp_path}/mlflow.db")
    exp = c.create_experiment("mmx-test")
    winner, loser = (c.create_run(exp).info.run_id for _ in range(2))
    fp = "0123456789abcdef" * 4
    ds = Dataset(tmp_path / "tiny", {"fingerprint": fp, "splits": {"train": {"n": 4}}})

    class Racing:  # the real store, but the first call loses the race that the winner's insert won
        def __init__(self, error: str) -> None:
            self.error, self.calls = error, 0

        def log_inputs(self, run_id, inputs) -> None:
            self.calls += 1
            if self.calls == 1:
                tracking.log_dataset(c, winner, ds, "train")
                raise MlflowException(self.error)
            c.log_inputs(run_id, inputs)

    racing = Racing("(sqlite3.IntegrityError) UNIQUE constraint failed: datasets.experiment_id, datasets.name")
    tracking.log_dataset(racing, loser, ds, "train")
    assert racing.calls == 2
    for rid in (winner, loser):
        (inp,) = c.get_run(rid).inputs.dataset_inputs
        assert inp.dataset.digest == fp[:36]
    with pytest.raises(MlflowException, match="disk I/O error"):  # any other failure is not retried
        tracking.log_dataset(Racing("(sqlite3.OperationalError) disk I/O error"), loser, ds, "train")


def test_a_stage_run_is_described_by_its_stage_files_comment() -> None:
    assert stage_description("s3").startswith("Step 3: MMEN. LiDAR gate and expert from s13")
    assert stage_description("s21_case3").endswith("(this run: case 3)")
    assert stage_description("s3_top2").startswith("Beyond the paper: MMEN with its main gate's two largest")
    assert stage_description("no_such_stage") == ""


def test_a_rewritten_result_does_not_mark_the_commit_dirty_but_a_code_change_does(tmp_path) -> None:
    import subprocess

    def git(*args: str) -> None:
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "table2.md").write_text("old\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "c")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    (tmp_path / "results" / "table2.md").write_text("new\n")  # a report rewrote a committed table
    assert tracking.git_commit(tmp_path) == head
    (tmp_path / "code.py").write_text("x = 2\n")
    tracking.git_commit.cache_clear()  # asked once per process: a command's runs all name one commit
    assert tracking.git_commit(tmp_path) == head + "-dirty"


def test_a_training_run_left_open_by_a_killed_register_is_finished_again(tmp_path, monkeypatch) -> None:
    import torch

    from mmx_bench import models
    from mmx_bench.train.checkpoints import stage_paths

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("MMX_RUNS_DIR", str(tmp_path / "runs"))
    c = tracking.client()
    exp = c.create_experiment(tracking.experiment_name("tiny"))

    def open_run(stage: str) -> str:  # a RUNNING training run, tagged as a stage opens it (mmx.stage end_to_end)
        tags = tracking.run_tags(tracking.run_kind(stage), tracking.run_stage_id(stage),
                                 tracking.run_network_id(stage, load_stage(stage)), "tiny", 0, "fp")
        rid = c.create_run(exp, run_name=f"{stage}-seed0", tags=tags).info.run_id
        c.log_param(rid, "stage", stage)
        return rid

    reopened, training = open_run("baseline"), open_run("netgated")
    final = stage_paths("tiny", 0).final("baseline")  # make writes it only after the run FINISHED
    final.parent.mkdir(parents=True)
    torch.save({"state_dict": {}, "meta": {"run_id": reopened}}, final)
    assert models.refinish_reopened(c, "tiny", "tiny") == [reopened]
    assert c.get_run(reopened).info.status == "FINISHED"
    assert c.get_run(training).info.status == "RUNNING"  # no file names it: a stage still training, left alone


def test_a_model_that_fails_to_log_leaves_its_training_run_finished(tmp_path, monkeypatch) -> None:
    import mlflow.pyfunc
    import pytest

    from mmx_bench import models

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    rid = tracking.log_finished_run("mmx-tiny", "baseline", tracking.run_tags("train", "baseline", "baseline"))

    def interrupted(**kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(mlflow.pyfunc, "log_model", interrupted)
    with pytest.raises(KeyboardInterrupt):
        models.log_model(rid, tmp_path / "weights.pt", models.input_example(None))
    assert tracking.client().get_run(rid).info.status == "FINISHED"  # not FAILED: its training results stand
