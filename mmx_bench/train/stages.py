"""Run one stage of the matrix: train, pick on val, evaluate on test, record in MLflow.

``mmx-bench train STAGE --profile P --seed S`` is what every Makefile stage target runs. The
rooms it uses: ``checkpoints`` (paths and the finished files), ``runtime`` (precision, threads),
``caches`` (teachers), ``evaluation`` (test metrics), ``tracking`` (MLflow tags and resume).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING

import torch
from lightning.pytorch.loggers import MLFlowLogger
from torch import nn

from mmx_bench import tracking
from mmx_bench.config import (
    Profile,
    StageConfig,
    load_stage,
    profile_tag,
    stage_description,
)
from mmx_bench.data.format import Dataset
from mmx_bench.io import atomic_write_text
from mmx_bench.nets.experts import FixedLidarWindows
from mmx_bench.train.caches import load_teachers, teacher_cache
from mmx_bench.train.checkpoints import (
    StageError,
    StagePaths,
    already_finished,
    build_net,
    init_from,
    load_final,
    save_final,
    stage_meta,
    stage_paths,
)
from mmx_bench.train.evaluation import evaluate_stage, flop_metrics
from mmx_bench.train.modules import StageModule
from mmx_bench.train.preflight import StageRequest, open_request
from mmx_bench.train.progress import StageClock
from mmx_bench.train.runtime import Runtime, quiet_lightning, trainer_kwargs
from mmx_bench.train.selection import chosen_window_metrics

if TYPE_CHECKING:
    from mlflow import MlflowClient


class StageLogger(MLFlowLogger):
    """Lightning's MLflow logger, except that it leaves the run open when ``fit`` ends: the
    stage marks it FINISHED itself, once the test evaluation is logged, so a FINISHED run
    always has its test metrics."""

    def finalize(self, status: str = "success") -> None:
        pass


def run_stage(stage: str, profile_name: str, seed: int, data_dir: Path | None = None,
              req: StageRequest | None = None) -> Path:
    """Open (check everything, before any long work; ``req`` if the caller has opened the request already),
    fit, record; returns the stage's finished file."""
    from lightning.pytorch.utilities import rank_zero_only

    quiet_lightning()
    req = req or open_request(stage, profile_name, data_dir)
    profile, cfg, uri, data_path, ds = req.profile, req.cfg, req.uri, req.data_path, req.ds
    if cfg.objective == "diagnose":  # evaluation only: nothing to train
        from mmx_bench.train.diagnosis import run_diagnosis

        return run_diagnosis(stage, req, seed, data_dir)
    fp = ds.fingerprint
    tag = profile_tag(profile_name, data_dir)
    paths = stage_paths(tag, seed)
    final = paths.final(stage)
    if already_finished(final, stage, seed, fp, build_net(cfg)):
        return final
    for need in cfg.needs:
        load_final(paths.final(need), fp, build_net(load_stage(need)))
    work = paths.workdir(stage)
    work.mkdir(parents=True, exist_ok=True)
    # Only rank 0 talks to MLflow and evaluates; DDP's other ranks train and leave (Lightning logs on rank 0).
    rank0 = rank_zero_only.rank == 0
    c = tracking.client(uri) if rank0 else None
    if rank0:
        lock = hold_stage_lock(work, stage, seed)  # noqa: F841 (held until this process exits)
        if restore_finished(c, work, final, fp, build_net(cfg)):
            print(f"[{stage} seed {seed}] restored {final} from its FINISHED MLflow run (not trained again)")
            return final

    job = _Job(stage, seed, profile, tag, uri, ds, work, final)
    clock = StageClock(work, resumes=_last_checkpoint(work).is_file())  # _fit resumes from it
    setup = _setup(stage, cfg, profile, seed, data_path, paths, fp)
    run_id = _open_run(c, job, cfg, setup.params) if rank0 else None
    try:
        net, best = _fit(setup, job, run_id, rank0, clock)
        if net is None:  # a DDP rank other than 0: its part is done
            return final
        metrics = _record(c, run_id, setup, net, best, job, clock)
    except BaseException:
        if rank0:
            c.set_terminated(run_id, "FAILED")
        raise
    summary = ", ".join(f"{a} {v:.4g}" for a, v in metrics.items()
                        if a.startswith(("test_mse", "gate_acc")) and "_bin" not in a)
    print(f"[{stage} seed {seed}] done in {metrics['wall_time_s']:.0f}s: {summary}", flush=True)
    return final


@dataclass(frozen=True)
class _Job:
    """Which stage trains where: the stage and seed, the profile and its tag, the MLflow store, the dataset,
    the work folder and the finished file it makes last."""

    stage: str
    seed: int
    profile: Profile
    tag: str
    uri: str
    ds: Dataset
    work: Path
    final: Path


@dataclass
class _Setup:
    """What a stage trains with: its settings, runtime, network, data, teachers and module."""

    cfg: StageConfig
    rt: Runtime
    net: nn.Module
    dm: object
    teachers: dict
    module: StageModule
    epochs: int
    params: dict


def _setup(stage: str, cfg: StageConfig, profile: Profile, seed: int, data_path: Path, paths: StagePaths,
           fp: str) -> _Setup:
    import lightning as L

    from mmx_bench.data.module import DriveDataModule

    L.seed_everything(seed, workers=True, verbose=False)
    rt = Runtime.of(profile, cfg)
    net = build_net(cfg)  # initialised after seeding
    init_from(net, cfg, paths, fp)
    tp = profile.train
    epochs = (cfg.epochs or tp.epochs) * cfg.schedule_factor
    k = cfg.samples_per_bin or tp.samples_per_bin
    dm = DriveDataModule(data_path, batch_size=tp.batch_size, samples_per_bin=k, seed=seed,
                         num_workers=tp.num_workers, eval_batch_size=tp.eval_batch_size)
    teachers = load_teachers(cfg, paths, fp, rt)  # once, for the caches and the evaluation
    teacher_logits = None
    if cfg.objective != "regress":
        teacher_logits = {s: teacher_cache(cfg, paths, dm, s, rt, teachers, seed, epochs) for s in ("train", "val")}
    module = StageModule(net, cfg, seed, fp, teacher_logits, channels_last=rt.channels_last)  # freezes, lays out
    params = {"stage": stage, "train_cases": ",".join(map(str, cfg.cases)), "epochs": epochs, "samples_per_bin": k,
              "data_dir": str(data_path), **{f"cfg.{a}": v for a, v in asdict(cfg).items()},
              **{f"train.{a}": v for a, v in asdict(tp).items()}}
    return _Setup(cfg, rt, net, dm, teachers, module, epochs, params)


def _open_run(c, job: _Job, cfg: StageConfig, params: dict) -> str:
    """The stage's MLflow run: an interrupted attempt's (reattached) or a new one, with its params, its
    dataset as an input and its stage file's comment as description."""
    stage, seed = job.stage, job.seed
    exp_id = tracking.experiment_id(c, tracking.experiment_name(job.profile.name))
    tags = tracking.run_tags(tracking.run_kind(stage), tracking.run_stage_id(stage),
                             tracking.run_network_id(stage, cfg), job.tag, seed, job.ds.fingerprint)
    tags["mlflow.note.content"] = stage_description(stage)
    run_id = tracking.resume_run_id(c, job.work)
    if run_id is None:
        run_id = c.create_run(exp_id, run_name=f"{stage}-seed{seed}", tags=tags).info.run_id
        atomic_write_text(job.work / "mlflow_run_id", run_id)
    else:
        c.update_run(run_id, status="RUNNING")
        print(f"[{stage} seed {seed}] resuming MLflow run {run_id}")
    try:
        existing = c.get_run(run_id).data.params
        c.log_batch(run_id, params=[tracking.param(a, v) for a, v in params.items() if a not in existing])
        tracking.log_dataset(c, run_id, job.ds, "train")  # a reattached run keeps its one input
    except BaseException:
        c.set_terminated(run_id, "FAILED")
        raise
    return run_id


def _last_checkpoint(work: Path) -> Path:
    """Lightning's checkpoint at the end of the last finished epoch (``save_last``): a stage resumes from it."""
    return work / "checkpoints" / "last.ckpt"


def _fit(setup: _Setup, job: _Job, run_id: str | None, rank0: bool,
         clock: StageClock) -> tuple[nn.Module | None, tuple[float, int, list[float]]]:
    """Train (resuming from the last Lightning checkpoint if one is there); rank 0 gets the best-on-val
    network back, in fp32 and the default memory layout, with its val score, the last training step and
    (the fixed windows only) each window's own val score."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint

    from mmx_bench.train.progress import EpochPrinter, FaultInjection
    from mmx_bench.train.selection import WindowBest

    profile, work = job.profile, job.work
    logger = StageLogger(experiment_name=tracking.experiment_name(profile.name), tracking_uri=job.uri,
                         run_id=run_id, log_model=False) if rank0 else False
    ckpt_cb = ModelCheckpoint(dirpath=work / "checkpoints", filename="best", monitor="val_loss", mode="min",
                              save_last=True)
    windows = WindowBest() if isinstance(setup.net, FixedLidarWindows) else None  # each window its own epoch
    callbacks = [ckpt_cb, EpochPrinter(job.stage, job.seed, clock), *([windows] if windows else [])]
    if os.environ.get("MMX_FAULT"):
        callbacks.append(FaultInjection(os.environ["MMX_FAULT"]))
    trainer = L.Trainer(max_epochs=setup.epochs, logger=logger, callbacks=callbacks,
                        deterministic=True, num_sanity_val_steps=0, enable_model_summary=False,
                        enable_progress_bar=sys.stderr.isatty(), default_root_dir=work, log_every_n_steps=5,
                        **trainer_kwargs(profile, setup.rt))
    last = _last_checkpoint(work)
    trainer.fit(setup.module, datamodule=setup.dm, ckpt_path=str(last) if last.is_file() else None)
    if trainer.global_rank != 0:
        return None, (float("nan"), trainer.global_step, [])
    best = torch.load(ckpt_cb.best_model_path, map_location="cpu", weights_only=False)["state_dict"]
    net = setup.net
    net.load_state_dict({k.removeprefix("net."): v for k, v in best.items() if k.startswith("net.")})
    score = windows.apply(net) if windows else float(ckpt_cb.best_model_score)
    net = net.float().cpu().to(memory_format=torch.contiguous_format)
    return net, (score, trainer.global_step, windows.scores if windows else [])


def _record(c, run_id: str, setup: _Setup, net: nn.Module, best: tuple[float, int, list[float]], job: _Job,
            clock: StageClock) -> dict[str, float]:
    """Evaluate on test, log metrics and artifacts, mark the run FINISHED, and only then make the file.
    ``best`` is the chosen checkpoint's val score, the last training step and the windows' own val scores:
    logged at that step, they are the run's latest ``val_mse`` and ``val_mse_window_*`` (MLflow's latest
    value is the one at the highest step, then the newest), not the last epoch's, logged there too."""
    from mlflow.entities import Metric

    cfg, fp, work = setup.cfg, job.ds.fingerprint, job.work
    metrics, artifacts = evaluate_stage(cfg, net, setup.dm, fp, work, setup.rt, setup.teachers)
    metrics |= flop_metrics(cfg, net, metrics)
    best_score, step, window_val = best
    metrics |= chosen_window_metrics(window_val, metrics) if window_val else {}
    metrics["val_mse" if cfg.objective == "regress" else "val_loss"] = best_score
    metrics["wall_time_s"] = clock.elapsed()  # over every attempt, if the stage was killed and resumed
    now = int(time.time() * 1000)
    c.log_batch(run_id, metrics=[Metric(a, float(v), now, step) for a, v in metrics.items()])
    meta = stage_meta(job.stage, cfg.network, fp, net, job.seed, job.tag, run_id, metrics)
    weights = work / "weights.pt"
    save_final(weights, net, meta)
    for a in [*artifacts, weights]:
        c.log_artifact(run_id, str(a))
    c.set_terminated(run_id, "FINISHED")
    os.replace(weights, job.final)  # last: the make target exists only for a finished, recorded stage
    return metrics


def hold_stage_lock(work: Path, stage: str, seed: int) -> IO[str]:
    """An exclusive lock on the stage's work folder for this process's lifetime: a second trainer of the
    same stage, seed and data refuses in one line instead of writing into the same run."""
    import fcntl

    f = open(work / ".lock", "a+")  # kept open: closing it would release the lock
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "?"
        f.close()
        raise StageError(f"stage {stage} seed {seed}: another trainer (PID {holder}) is running it ({work}/.lock); "
                         "wait for it or stop it") from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f


def restore_finished(c: MlflowClient, work: Path, final: Path, fingerprint: str, net: nn.Module) -> bool:
    """If this stage's run already FINISHED (an interrupt came after it was recorded, and make then
    deleted the ``.pt``), put its weights back from MLflow instead of training a second run."""
    f = work / "mlflow_run_id"
    if not f.is_file():
        return False
    rid = f.read_text().strip()
    try:
        if c.get_run(rid).info.status != "FINISHED":
            return False
        local = Path(tracking.download_artifact(rid, "weights.pt", str(work)))
    except Exception:
        return False
    load_final(local, fingerprint, net)  # the same refusals as for the file itself
    os.replace(local, final)
    return True
