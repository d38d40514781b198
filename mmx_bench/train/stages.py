"""Run one stage of the matrix: train, pick on val, evaluate on test, record in MLflow.

``mmx-bench train STAGE --profile P --seed S`` is what every Makefile stage target runs.
A finished stage leaves ``runs/<tag>/seed<S>/<STAGE>.pt`` (the make target): the best
weights on the val split, the dataset fingerprint and the network's architecture id.
Later stages load their inits and teachers from those files, refusing one made from
another dataset or another version of the network.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from lightning.pytorch.loggers import MLFlowLogger
from torch import nn

from mmx_bench import evaluate, tracking
from mmx_bench.config import Profile, StageConfig, data_root, list_stages, load_profile, load_stage, runs_root
from mmx_bench.data.module import batch_loader
from mmx_bench.io import atomic_write_bytes, atomic_write_text
from mmx_bench.nets import create_network, network_spec
from mmx_bench.nets.gates import LidarGate, MainGate, window_gate_value
from mmx_bench.sensors import FAILURE_CASES, apply_failure
from mmx_bench.train.modules import N_TEACHER_SLOTS, StageModule, channels_last_inputs, gate_outputs, slot_inputs

GATE_MODULES = {"lidar_gate": LidarGate, "main_gate": MainGate}


class StageLogger(MLFlowLogger):
    """Lightning's MLflow logger, except that it leaves the run open when ``fit`` ends: the
    stage marks it FINISHED itself, once the test evaluation is logged, so a FINISHED run
    always has its test metrics."""

    def finalize(self, status: str = "success") -> None:
        pass


class StageError(RuntimeError):
    """A stage cannot run as asked (missing or mismatched checkpoint, ...)."""


# --- where things live -----------------------------------------------------------------
def profile_tag(profile: str, data_dir: Path | None) -> str:
    """``<profile>``, or ``<profile>-<folder>`` when training on a user's dataset (docs/design.md section 7)."""
    return profile if data_dir is None else f"{profile}-{Path(data_dir).resolve().name}"


def default_data_dir(profile: str) -> Path:
    return data_root() / profile


@dataclass(frozen=True)
class StagePaths:
    root: Path  # runs/<tag>/seed<S>

    def final(self, stage: str) -> Path:
        return self.root / f"{stage}.pt"

    def workdir(self, stage: str) -> Path:
        return self.root / stage

    def cache(self, name: str) -> Path:
        return self.root / "cache" / f"{name}.pt"


def stage_paths(tag: str, seed: int) -> StagePaths:
    return StagePaths(runs_root() / tag / f"seed{seed}")


# --- networks and checkpoints ----------------------------------------------------------
def build_net(cfg: StageConfig) -> nn.Module:
    if cfg.network in GATE_MODULES:
        return GATE_MODULES[cfg.network]()
    return create_network(cfg.network)


def arch_id(net: nn.Module) -> str:
    """A fingerprint of the architecture: module tree and parameter shapes."""
    desc = repr(net) + json.dumps([(k, list(v.shape)) for k, v in net.state_dict().items()])
    return hashlib.sha256(desc.encode()).hexdigest()[:16]


def save_final(path: Path, net: nn.Module, meta: dict) -> None:
    buf = io.BytesIO()
    torch.save({"state_dict": net.state_dict(), "meta": meta}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_final(path: Path, fingerprint: str, net: nn.Module | None = None) -> dict:
    """Load a finished stage's file, refusing one from another dataset or network version."""
    if not path.is_file():
        raise StageError(f"{path}: missing; run its stage first (make runs it as a dependency)")
    ck = torch.load(path, map_location="cpu", weights_only=True)
    meta = ck["meta"]
    if meta["dataset"] != fingerprint:
        raise StageError(f"{path}: made from dataset {meta['dataset']}, this run uses {fingerprint}; "
                         "delete it (or the runs/ folder) to retrain")
    if net is not None and meta["arch"] != arch_id(net):
        raise StageError(f"{path}: made by another version of network {meta['network']!r} "
                         f"(arch {meta['arch']}, now {arch_id(net)}); delete it to retrain")
    return ck


def load_stage_net(stage: str, paths: StagePaths, fingerprint: str) -> nn.Module:
    """A finished stage's network with its checkpoint's weights (refusing a stale or missing file)."""
    net = build_net(load_stage(stage))
    net.load_state_dict(load_final(paths.final(stage), fingerprint, net)["state_dict"])
    return net


def init_from(net: nn.Module, cfg: StageConfig, paths: StagePaths, fingerprint: str) -> None:
    """Copy the modules ``cfg.init`` names from earlier stages' checkpoints."""
    for prefix, src in cfg.init.items():
        stage, _, sub = src.partition(":")
        src_cfg = load_stage(stage)
        ck = load_final(paths.final(stage), fingerprint, build_net(src_cfg))
        sd = {k.removeprefix(f"{sub}.") if sub else k: v for k, v in ck["state_dict"].items()
              if not sub or k.startswith(f"{sub}.")}
        target = net.get_submodule(prefix) if prefix else net
        target.load_state_dict(sd, strict=True)


# --- teacher caches (computed once per dataset and teacher) ------------------------------
def scored_by_s21(cfg: StageConfig) -> bool:
    """The five s21 networks score this stage's main gate (Table I's gate_acc): s22's and mmen_e2e's."""
    return all(f"s21_case{c}" in cfg.needs for c in FAILURE_CASES)


def load_teachers(cfg: StageConfig, paths: StagePaths, fingerprint: str, rt: Runtime) -> dict:
    """The output functions of the stages ``cfg.needs`` names that this stage runs: the distillation
    teachers, or the s21 networks that score a main gate; none for a plain regression stage."""
    if cfg.objective == "regress" and not scored_by_s21(cfg):
        return {}
    out = {}
    for n in cfg.needs:
        out[n] = network_outputs(load_stage_net(n, paths, fingerprint), rt)
    return out


def teacher_cache(cfg: StageConfig, paths: StagePaths, dm, fingerprint: str, split: str, rt: Runtime,
                  teachers: dict) -> torch.Tensor:
    """Teacher logits for every sample of ``split``: ``[N, slots, k]``.

    s12: the s11 gate on clean inputs (1 slot). s22: each case's s21 teacher on that case's
    inputs, case 1 with all four camera draws (8 slots, see ``modules.slot_inputs``).
    """
    names = cfg.needs
    key = hashlib.sha256(json.dumps([fingerprint, split, [
        hashlib.sha256(paths.final(n).read_bytes()).hexdigest() for n in names]]).encode()).hexdigest()[:16]
    path = paths.cache(f"{'+'.join(names) if len(names) == 1 else 's21'}-{split}-{key}")
    if path.is_file():
        return torch.load(path, weights_only=True)
    if cfg.objective == "distill_lidar_gate":
        slots = [(0, -1, teachers[names[0]])]
    else:
        slots = [(c, cam, teachers[f"s21_case{c}"]) for c, cam in slot_inputs()]
        assert len(slots) == N_TEACHER_SLOTS
    print(f"[{cfg.network}] caching teacher outputs on {split}: {len(slots)} input variants", flush=True)
    n = len(dm.dataset.split(split))
    out = None
    with torch.inference_mode():
        for batch in batch_loader(dm.data(split), dm.eval_batch_size):
            idx = batch["index"]
            for j, (case, cam, t) in enumerate(slots):
                cams, lidar = apply_failure(batch["cams"].to(rt.device), batch["lidar"].to(rt.device),
                                            torch.full_like(idx, case), torch.full_like(idx, cam))
                logits = t(cams, lidar)["gate_logits"].cpu()
                if out is None:
                    out = torch.zeros(n, len(slots), logits.shape[1])
                out[idx, j] = logits.float()
    assert out is not None
    buf = io.BytesIO()
    torch.save(out, buf)
    atomic_write_bytes(path, buf.getvalue())
    return out


# --- evaluation after training ---------------------------------------------------------
@dataclass(frozen=True)
class Runtime:
    """How a stage trains and evaluates: the device, its precision (resolved once) and memory format."""

    device: str = "cpu"
    precision: str = "32-true"  # a Lightning precision, after the bf16 fallback
    channels_last: bool = False

    @property
    def bf16(self) -> bool:
        return self.precision.startswith("bf16")

    @classmethod
    def of(cls, profile: Profile, cfg: StageConfig | None = None) -> Runtime:
        """The profile's settings, where the stage (a precision check) sets none of its own."""
        t = profile.train
        own_precision = cfg.precision if cfg is not None else None
        own_layout = cfg.channels_last if cfg is not None else None
        device = "cuda" if t.accelerator in ("gpu", "cuda", "auto") and torch.cuda.is_available() else "cpu"
        return cls(device, resolve_precision(own_precision or t.precision, t.accelerator),
                   t.channels_last if own_layout is None else own_layout)


def network_outputs(net: nn.Module, rt: Runtime = Runtime()):
    """``fn(cams, lidar) -> outputs`` for the evaluation loop, in the profile's precision and layout.

    It runs a copy of ``net`` on the runtime's device and layout; ``net`` itself is left as it was.
    """
    net = copy.deepcopy(net).to(rt.device).eval()
    if rt.channels_last:
        net = net.to(memory_format=torch.channels_last)
    base = (lambda cams, lidar: gate_outputs(net, cams, lidar)) if isinstance(net, LidarGate | MainGate) \
        else net.forward_aux

    def fn(cams: torch.Tensor, lidar: torch.Tensor) -> dict[str, torch.Tensor]:
        if rt.channels_last:
            cams, lidar = channels_last_inputs(cams, lidar)
        with torch.autocast(rt.device, dtype=torch.bfloat16, enabled=rt.bf16):
            out = base(cams, lidar)
        return {k: v.float() if v.is_floating_point() else v for k, v in out.items()}

    return fn


def evaluate_stage(
    stage: str, cfg: StageConfig, net: nn.Module, dm, fingerprint: str, out_dir: Path, rt: Runtime, teachers: dict,
) -> tuple[dict[str, float], list[Path]]:
    """Test metrics of docs/design.md section 6 and the per-sample predictions artifact."""
    fn = network_outputs(net, rt)
    metrics: dict[str, float] = {}
    tables = []
    if cfg.network in GATE_MODULES:
        eval_cases = [0] if cfg.objective == "distill_lidar_gate" else list(FAILURE_CASES)
    elif network_spec(cfg.network).stage == "s21":
        # A stage-2.1 network only ever saw its own case: elsewhere (say LiDAR on, for the one
        # trained with LiDAR off) its BatchNorm statistics make the outputs meaningless.
        eval_cases = list(cfg.cases)
    else:
        eval_cases = [0, *FAILURE_CASES] if network_spec(cfg.network).multimodal else [0]
    loader = dm.test_dataloader()
    for case in eval_cases:
        pred = evaluate.predict(fn, loader, case, fingerprint, "test", rt.device)
        if "pred" in pred:
            metrics[f"test_mse_case{case}"] = evaluate.mse(pred)
        if "nonfinite" in pred and case == eval_cases[0]:  # read as "no return" (docs/design.md section 8c)
            metrics["test_nonfinite_values"] = float(pred["nonfinite"].sum())
        if scored_by_s21(cfg) and case in FAILURE_CASES:
            t = evaluate.predict(teachers[f"s21_case{case}"], loader, case, fingerprint, "test", rt.device)
            pred.setdefault("route", pred["gate_logits"].argmax(1))
            pred["teacher_route"] = t["gate_logits"].argmax(1)
            metrics[f"gate_acc_case{case}"] = float(100 * np.mean(pred["route"] == pred["teacher_route"]))
        if cfg.objective == "distill_lidar_gate":
            t = evaluate.predict(teachers[cfg.needs[0]], loader, 0, fingerprint, "test", rt.device)
            t_gl = window_gate_value(torch.from_numpy(t["gate_logits"])).numpy()
            pred["teacher_g_l"] = t_gl
            metrics["test_gl_mse"] = float(np.mean((pred["g_l"] - t_gl) ** 2))
            metrics["test_window_acc"] = float(100 * np.mean(pred["gate_logits"].argmax(1) == t["gate"].argmax(1)))
        if "route" in pred and case != 0:
            for name, frac in evaluate.selection_fractions(pred["route"]).items():
                metrics[f"select_case{case}_{name}"] = frac
        if "window_steer" in pred:
            metrics |= evaluate.window_metrics(pred)
        g = evaluate.gate_probabilities(pred)
        if g is not None:  # the gate's confidence and expert usage (Fig. 8)
            metrics |= {_per_case(k, case): v for k, v in evaluate.gate_stats(g).items()}
        tables.append(evaluate.flatten_for_csv(pred))
    if all(f"test_mse_case{c}" in metrics for c in FAILURE_CASES):
        metrics["test_mse_avg"] = float(np.mean([metrics[f"test_mse_case{c}"] for c in FAILURE_CASES]))
    pred_path = out_dir / "predictions_test.csv"
    atomic_write_text(pred_path, predictions_csv(tables))
    return metrics, [pred_path]


def predictions_csv(tables: list[dict[str, np.ndarray]]) -> str:
    """Per-sample tables (one per case, flattened) as one CSV; a column a table lacks is empty there."""
    cols = list(dict.fromkeys(k for t in tables for k in t))
    rows = [",".join(cols)]
    for t in tables:
        n = len(t["index"])
        arrs = [t.get(c, np.full(n, np.nan)) for c in cols]
        rows += [",".join(_fmt(a[i]) for a in arrs) for i in range(n)]
    return "\n".join(rows) + "\n"


def _per_case(key: str, case: int) -> str:
    """gate_max -> gate_max_case2; usage_lidar -> usage_case2_lidar (named like select_case2_lidar)."""
    if key.startswith("usage_"):
        return f"usage_case{case}_{key.removeprefix('usage_')}"
    return f"{key}_case{case}"


def _fmt(x: object) -> str:
    if isinstance(x, float | np.floating):
        return "" if np.isnan(x) else f"{x:.6g}"
    return str(x)


def flop_metrics(cfg: StageConfig, net: nn.Module, metrics: dict[str, float]) -> dict[str, float]:
    """flops_fvcore, flops_paper and params of the trained network (MMEN: weighted by its test routes)."""
    from mmx_bench import flops

    if cfg.network in GATE_MODULES:
        return {"params": float(sum(p.numel() for p in net.parameters()))}
    spec = network_spec(cfg.network)
    rows = spec.rows
    if not rows:
        fc = flops.count_flops(net)
        return {"flops_fvcore": fc.fvcore, "flops_paper": fc.paper, "params": float(fc.params)}
    counts = {r.id: flops.count_flops(flops.row_module(r, spec)) for r in rows}
    out = {"params": float(sum(p.numel() for p in net.parameters()))}
    if len(rows) == 1:
        fc = counts[rows[0].id]
        return out | {"flops_fvcore": fc.fvcore, "flops_paper": fc.paper}
    # MMEN: each route's count, and the mean over the routes it took on the test cases 1-5.
    lidar_share = np.mean([metrics.get(f"select_case{c}_lidar", 0.0) for c in FAILURE_CASES])
    by_route = {("lidar" if r.route == 3 else "camera"): counts[r.id] for r in rows}
    for k, fc in by_route.items():
        out[f"flops_paper_{k}"] = fc.paper
        out[f"flops_fvcore_{k}"] = fc.fvcore
    for kind in ("paper", "fvcore"):
        lid, cam = getattr(by_route["lidar"], kind), getattr(by_route["camera"], kind)
        out[f"flops_{kind}"] = float(lidar_share * lid + (1 - lidar_share) * cam)
    return out


# --- the run -----------------------------------------------------------------------------
def cpu_has_native_bf16() -> bool:
    """AVX-512 BF16 or AMX: bf16 runs natively (elsewhere oneDNN emulates it, slower than fp32)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


def resolve_precision(precision: str, accelerator: str) -> str:
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if precision.startswith("bf16") and on_cpu and not cpu_has_native_bf16():
        print(f"[precision] this CPU has no native bf16 (avx512_bf16 / amx_bf16): using 32-true, not {precision}")
        return "32-true"
    return precision


def trainer_kwargs(profile: Profile, rt: Runtime) -> dict:
    t = profile.train
    return {"accelerator": t.accelerator, "devices": t.devices, "num_nodes": t.num_nodes, "strategy": t.strategy,
            "precision": rt.precision}


def quiet_lightning() -> None:
    """Keep stage logs to what a user needs: Lightning's tips and third-party deprecations are noise here."""
    import logging
    import warnings

    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda",
                 "lightning.fabric.utilities.seed", "mlflow.store.db.utils", "alembic.runtime.migration"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for msg in (".*LeafSpec.*", ".*does not have many workers.*", ".*exists and is not empty.*",
                ".*smaller than the logging interval.*", ".*litlogger.*", ".*TPU available.*",
                ".*module\\(s\\) in eval mode.*", ".*but have no `val_dataloader`.*"):
        warnings.filterwarnings("ignore", message=msg)


def run_stage(stage: str, profile_name: str, seed: int, data_dir: Path | None = None) -> Path:
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.utilities import rank_zero_only

    from mmx_bench.data.format import verified_dataset
    from mmx_bench.data.module import DriveDataModule
    from mmx_bench.train.progress import EpochPrinter, FaultInjection

    quiet_lightning()
    # Everything that can be refused is checked before any long work.
    profile = load_profile(profile_name)
    cfg = load_stage(stage)
    if cfg.objective == "diagnose":  # evaluation only: nothing to train
        from mmx_bench.train.diagnosis import run_diagnosis

        return run_diagnosis(stage, cfg, profile, seed, data_dir)
    uri = tracking.check_tracking_uri()
    data_path = Path(data_dir) if data_dir is not None else default_data_dir(profile_name)
    # manifest, files, dtypes, shapes, value ranges and content hashes (a full scan the first time only)
    ds = verified_dataset(data_path, runs_root() / ".verified")
    fp = ds.fingerprint
    tag = profile_tag(profile_name, data_dir)
    paths = stage_paths(tag, seed)
    final = paths.final(stage)
    net = build_net(cfg)
    if final.is_file():
        load_final(final, fp, net)  # refuses a stale file instead of silently keeping it
        print(f"[{stage} seed {seed}] already finished: {final}")
        return final
    for need in cfg.needs:
        load_final(paths.final(need), fp, build_net(load_stage(need)))

    t0 = time.time()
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
    teacher = None
    if cfg.objective != "regress":
        teacher = {s: teacher_cache(cfg, paths, dm, fp, s, rt, teachers) for s in ("train", "val")}
    module = StageModule(net, cfg, seed, fp, teacher, channels_last=rt.channels_last)

    work = paths.workdir(stage)
    work.mkdir(parents=True, exist_ok=True)
    # Only rank 0 talks to MLflow and evaluates; DDP's other ranks train and leave (Lightning logs on rank 0).
    rank0 = rank_zero_only.rank == 0
    c = tracking.client(uri) if rank0 else None
    run_id = None
    if rank0:
        lock = hold_stage_lock(work, stage, seed)  # noqa: F841 (held until this process exits)
        if restore_finished(c, work, final, fp, net):
            print(f"[{stage} seed {seed}] restored {final} from its FINISHED MLflow run (not trained again)")
            return final
        exp_name = tracking.experiment_name(profile_name)
        exp_id = tracking.experiment_id(c, exp_name)
        tags = tracking.run_tags(run_kind(stage), run_stage_id(stage), run_network_id(stage, cfg), tag, seed, fp)
        run_id = resume_run_id(c, work)
        if run_id is None:
            run_id = c.create_run(exp_id, run_name=f"{stage}-seed{seed}", tags=tags).info.run_id
            atomic_write_text(work / "mlflow_run_id", run_id)
        else:
            c.update_run(run_id, status="RUNNING")
            print(f"[{stage} seed {seed}] resuming MLflow run {run_id}")
    logger = StageLogger(experiment_name=exp_name, tracking_uri=uri, run_id=run_id, log_model=False) if rank0 \
        else False
    params = {"stage": stage, "train_cases": ",".join(map(str, cfg.cases)), "epochs": epochs, "samples_per_bin": k,
              "data_dir": str(data_path), **{f"cfg.{a}": v for a, v in asdict(cfg).items()},
              **{f"train.{a}": v for a, v in asdict(tp).items()}}
    try:
        if rank0:
            existing = c.get_run(run_id).data.params
            c.log_batch(run_id, params=[_param(a, v) for a, v in params.items() if a not in existing])
        ckpt_cb = ModelCheckpoint(dirpath=work / "checkpoints", filename="best", monitor="val_loss", mode="min",
                                  save_last=True)
        callbacks = [ckpt_cb, EpochPrinter(stage, seed)]
        if os.environ.get("MMX_FAULT"):
            callbacks.append(FaultInjection(os.environ["MMX_FAULT"]))
        trainer = L.Trainer(max_epochs=epochs, logger=logger, callbacks=callbacks,
                            deterministic=True, num_sanity_val_steps=0, enable_model_summary=False,
                            enable_progress_bar=sys.stderr.isatty(), default_root_dir=work, log_every_n_steps=5,
                            **trainer_kwargs(profile, rt))
        last = work / "checkpoints" / "last.ckpt"
        trainer.fit(module, datamodule=dm, ckpt_path=str(last) if last.is_file() else None)
        if trainer.global_rank != 0:
            return final
        best = torch.load(ckpt_cb.best_model_path, map_location="cpu", weights_only=False)["state_dict"]
        net.load_state_dict({k.removeprefix("net."): v for k, v in best.items() if k.startswith("net.")})
        net = net.float().cpu().to(memory_format=torch.contiguous_format)
        metrics, artifacts = evaluate_stage(stage, cfg, net, dm, fp, work, rt, teachers)
        metrics |= flop_metrics(cfg, net, metrics)
        metrics["val_mse" if cfg.objective == "regress" else "val_loss"] = float(ckpt_cb.best_model_score)
        metrics["wall_time_s"] = time.time() - t0
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        c.log_batch(run_id, metrics=[Metric(a, float(v), now, 0) for a, v in metrics.items()])
        meta = {"stage": stage, "network": cfg.network, "dataset": fp, "arch": arch_id(net), "seed": seed,
                "profile": tag, "run_id": run_id, "metrics": metrics}
        weights = work / "weights.pt"
        save_final(weights, net, meta)
        for a in [*artifacts, weights]:
            c.log_artifact(run_id, str(a))
        c.set_terminated(run_id, "FINISHED")
        os.replace(weights, final)  # last: the make target exists only for a finished, recorded stage
    except BaseException:
        if rank0:
            c.set_terminated(run_id, "FAILED")
        raise
    summary = ", ".join(f"{a} {v:.4g}" for a, v in metrics.items()
                        if a.startswith(("test_mse", "gate_acc")) and "_bin" not in a)
    print(f"[{stage} seed {seed}] done in {metrics['wall_time_s']:.0f}s: {summary}", flush=True)
    return final


def is_matrix_stage(stage: str) -> bool:
    return stage in list_stages("matrix")


def run_kind(stage: str) -> str:
    """The ``mmx.kind`` tag: ``train`` for the main matrix (what Tables I-III read), ``diagnosis`` for
    ``make diagnose``'s stages, ``ablation`` for the ablations and checks."""
    if is_matrix_stage(stage):
        return "train"
    return "diagnosis" if stage in list_stages("diagnosis") else "ablation"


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


def _param(k: str, v: object):
    from mlflow.entities import Param

    return Param(k, str(v)[:6000])


def hold_stage_lock(work: Path, stage: str, seed: int):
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


def restore_finished(c, work: Path, final: Path, fingerprint: str, net: nn.Module) -> bool:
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


def resume_run_id(c, work: Path) -> str | None:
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


def threads_from_env() -> None:
    n = os.environ.get("MMX_THREADS")
    if n:
        torch.set_num_threads(int(n))

