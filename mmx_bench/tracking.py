"""MLflow for the whole suite: tracking URI, tags, run queries, finished runs in one call.

The trainer (``train/stages.py``: Lightning's logger, then the test metrics and the weights) and the
models (``models.py``: pyfunc models and the registry) log through MLflow's own APIs, with the client
and tags made here.

The tracking URI is always passed explicitly (MLflow 3 refuses the old ``./mlruns``
file store that some integrations fall back to): ``MLFLOW_TRACKING_URI`` if set, else
``sqlite:///<repo>/mlflow.db``. Tags follow docs/design.md section 6.
"""

from __future__ import annotations

import logging
import os
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

from mmx_bench.config import REPO_ROOT, StageConfig, list_stages

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Param, Run

    from mmx_bench.data.format import Dataset

DEFAULT_DB = REPO_ROOT / "mlflow.db"
FLOPS_EXPERIMENT = "mmx-flops"
BENCH_EXPERIMENT = "mmx-bench"


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message names the URI."""


def tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{DEFAULT_DB}"


def experiment_name(profile: str) -> str:
    return f"mmx-{profile}"


def check_tracking_uri(uri: str | None = None, timeout_s: float = 5.0) -> str:
    """Fail fast, before any long work, when the store cannot be reached or written."""
    uri = uri or tracking_uri()
    if uri.startswith("sqlite:///"):
        _check_sqlite(uri)
    elif uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s) as r:
                if r.status != 200:
                    raise TrackingError(f"MLFLOW_TRACKING_URI={uri}: /health answered HTTP {r.status}")
        except (urllib.error.URLError, OSError) as e:
            raise TrackingError(f"MLFLOW_TRACKING_URI={uri}: unreachable ({e})") from None
    elif uri.startswith("file:") or "://" not in uri:
        raise TrackingError(
            f"MLFLOW_TRACKING_URI={uri}: a file store; MLflow 3 needs a database or server, e.g. sqlite:///mlflow.db"
        )
    return uri


def _check_sqlite(uri: str) -> None:
    """An SQLite store: its folder writable, the file (if there) a readable, writable SQLite database."""
    db = Path(uri.removeprefix("sqlite:///"))
    folder = db.parent if str(db.parent) else Path(".")
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        raise TrackingError(f"MLFLOW_TRACKING_URI={uri}: folder {folder} does not exist or is not writable")
    if db.is_dir():
        raise TrackingError(f"MLFLOW_TRACKING_URI={uri}: {db} is a directory, expected an SQLite file")
    if not db.is_file():
        return
    if not os.access(db, os.R_OK | os.W_OK):
        raise TrackingError(f"MLFLOW_TRACKING_URI={uri}: {db} is read-only (the runs must be written)")
    with open(db, "rb") as f:
        head = f.read(16)
    if head and head != b"SQLite format 3\x00":
        raise TrackingError(f"MLFLOW_TRACKING_URI={uri}: {db} is not an SQLite database (its first bytes "
                            f"are {head[:8]!r})")


@cache
def git_commit(root: Path = REPO_ROOT) -> str:
    """HEAD's commit, marked ``-dirty`` when a tracked file other than a result differs from it: the
    reports rewrite the committed ``results/`` as they run, and that is no change of the code."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)results"],
                               cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_commit(run: Run) -> str:
    """The commit a finished run was made at, short (12 characters), keeping :func:`git_commit`'s "-dirty" mark of
    a run from a changed tree; "?" if it has none."""
    commit = run.data.tags.get("mlflow.source.git.commit", "?")
    return commit[:12] + ("-dirty" if commit.endswith("-dirty") else "")


# The mmx-bench subcommand that makes each kind of run: the MLflow UI's Source column names it.
SOURCE_COMMAND = {"train": "train", "ablation": "train", "diagnosis": "train", "drive": "drive-net",
                  "robustness": "robustness-net"}


def run_tags(kind: str, stage: str, network: str, profile: str = "-", seed: int | str = "-",
             dataset: str = "-") -> dict[str, str]:
    """The tags every run carries (docs/design.md section 6), with where it came from (the Source column)."""
    return {
        "mmx.kind": kind,
        "mmx.stage": stage,
        "mmx.network": network,
        "mmx.profile": profile,
        "mmx.seed": str(seed),
        "mmx.dataset": dataset,
        "mlflow.source.git.commit": git_commit(),
        "mlflow.source.name": f"mmx-bench {SOURCE_COMMAND.get(kind, kind)}",
        "mlflow.source.type": "LOCAL",
    }


DIGEST_CHARS = 36  # MLflow refuses a longer dataset digest


def log_dataset(c: MlflowClient, run_id: str, ds: Dataset, context: str) -> None:
    """The run's dataset as an MLflow dataset input (the runs table's Dataset column): named after its
    folder, its fingerprint as digest (the first 36 characters, MLflow's limit; ``mmx.dataset`` holds it
    whole), its path as source, ``context`` the split it is used for here
    (``train``: a stage fits on train and picks on val; ``test``: drive and robustness read test)."""
    import json

    from mlflow.entities import Dataset as MlflowDataset
    from mlflow.entities import DatasetInput, InputTag

    entry = MlflowDataset(name=ds.path.name, digest=ds.fingerprint[:DIGEST_CHARS], source_type="local",
                          source=json.dumps({"uri": ds.path.resolve().as_uri()}),
                          profile=json.dumps({"frames": ds.frames}))
    inputs = [DatasetInput(entry, [InputTag("mlflow.data.context", context)])]
    try:
        c.log_inputs(run_id, inputs)
    except Exception as e:  # lost MLflow's look-then-insert race for the dataset's row (make -j2, new data):
        if "unique constraint" not in str(e).lower():  # the winner's row is there now, so a retry only links it
            raise
        c.log_inputs(run_id, inputs)


def client(uri: str | None = None) -> MlflowClient:  # mlflow imported lazily: it is slow to import
    for name in ("alembic", "mlflow.store.db.utils"):
        logging.getLogger(name).setLevel(logging.WARNING)
    from mlflow import MlflowClient

    uri = uri or tracking_uri()
    if not uri.startswith("sqlite:///"):
        return MlflowClient(tracking_uri=uri)
    # The first use creates and migrates the database; two stages starting at once (make -j2)
    # would race on the migration, so the client is made and first used under a file lock.
    import fcntl

    db = Path(uri.removeprefix("sqlite:///"))
    with open(f"{db}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            c = MlflowClient(tracking_uri=uri)
            c.search_experiments(max_results=1)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return c


def artifact_location(uri: str) -> str | None:
    """Artifacts of a local sqlite store live beside it in ``mlartifacts/``; a server decides its own."""
    if uri.startswith("sqlite:///"):
        return (Path(uri.removeprefix("sqlite:///")).resolve().parent / "mlartifacts").as_uri()
    return None


def experiment_id(c: MlflowClient, name: str) -> str:
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    try:
        return c.create_experiment(name, artifact_location=artifact_location(c.tracking_uri))
    except Exception:  # another process created it in between (make -j2)
        exp = c.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def find_runs(c: MlflowClient, experiment: str, filter_string: str = "",
              statuses: tuple[str, ...] = ("FINISHED",)) -> list[Run]:
    """Runs of ``experiment`` matching an MLflow filter, newest first, with one of ``statuses``."""
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs = []
    token = None
    while True:
        page = c.search_runs([exp.experiment_id], filter_string, max_results=1000,
                             order_by=["attributes.start_time DESC"], page_token=token)
        runs += [r for r in page if r.info.status in statuses]
        token = page.token
        if not token:
            return runs


def download_artifact(run_id: str, path: str, dst: str) -> str:
    """A run's artifact ``path`` into folder ``dst``; returns the local path (no progress bar per file)."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    return client().download_artifacts(run_id, path, dst)


def log_finished_run(
    experiment: str,
    run_name: str,
    tags: Mapping[str, str],
    params: Mapping[str, object] = {},
    metrics: Mapping[str, float] = {},
    artifacts: tuple[Path, ...] = (),
    uri: str | None = None,
    dataset: Dataset | None = None,
) -> str:
    """Log a complete run in one go (FLOP counts, benchmarks, drives); returns its run id. ``dataset``:
    the dataset whose test split it read, as a dataset input."""
    from mlflow.entities import Metric, Param, RunTag

    c = client(uri)
    now = int(time.time() * 1000)
    run = c.create_run(experiment_id(c, experiment), run_name=run_name, tags=dict(tags))
    rid = run.info.run_id
    try:
        if dataset is not None:
            log_dataset(c, rid, dataset, "test")
        c.log_batch(
            rid,
            metrics=[Metric(k, float(v), now, 0) for k, v in metrics.items()],
            params=[Param(k, str(v)) for k, v in params.items()],
            tags=[RunTag("mlflow.runName", run_name)],
        )
        for a in artifacts:
            c.log_artifact(rid, str(a))
    except BaseException:
        c.set_terminated(rid, "FAILED")
        raise
    c.set_terminated(rid, "FINISHED")
    return rid


# --- the runs of the matrix's stages -----------------------------------------------------
def is_matrix_stage(stage: str) -> bool:
    return stage in list_stages("matrix", strict=False)


def run_kind(stage: str) -> str:
    """The ``mmx.kind`` tag: ``train`` for the main matrix (what Tables I-III read), ``diagnosis`` for
    ``make diagnose``'s stages, ``ablation`` for the ablations and checks."""
    if is_matrix_stage(stage):
        return "train"
    return "diagnosis" if stage in list_stages("diagnosis", strict=False) else "ablation"


def run_stage_id(stage: str) -> str:
    """The ``mmx.stage`` tag: s11 .. s3 for MMEN's stages, ``end_to_end`` for the other networks of
    the matrix, the stage itself for an ablation or check."""
    if not is_matrix_stage(stage):
        return stage
    return stage if stage[:1] == "s" and stage[1:2].isdigit() else "end_to_end"


def run_network_id(stage: str, cfg: StageConfig) -> str:
    """The ``mmx.network`` tag: the network id; the stage for the s11 / s21 networks and for
    ablations and checks (so that they never stand in for the matrix's networks)."""
    return stage if stage.startswith(("s11", "s21")) or not is_matrix_stage(stage) else cfg.network


def param(k: str, v: object) -> Param:
    from mlflow.entities import Param

    return Param(k, str(v)[:6000])


def resume_run_id(c: MlflowClient, work: Path) -> str | None:
    """The MLflow run of an interrupted attempt at this stage, to reattach to (never a finished one)."""
    f = work / "mlflow_run_id"
    if not f.is_file():
        return None
    rid = f.read_text().strip()
    try:
        run = c.get_run(rid)
    except Exception:
        return None
    return rid if run.info.status != "FINISHED" else None
