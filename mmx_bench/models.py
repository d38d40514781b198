"""Trained networks as MLflow models, and the model registry (``make register``).

Each finished training run of a steering network gets a ``model`` (an MLflow pyfunc model: the raw batch
in, the steering out, with a signature and a one-sample input example), so the UI's Models column is
filled and ``mlflow.pyfunc.load_model("runs:/<id>/model")`` runs it anywhere the suite is installed. The
final networks of the comparison (MMEN, BL, NG, SD) of each seed are then registered as
``mmx-<tag>-<network>``, one version per seed, tagged with the seed, the dataset fingerprint and the test
metrics. Logging the models is a step of its own, after training: a stage run does not pay for it, and
running it again adds nothing that is there already.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import mlflow.pyfunc
import numpy as np
import torch

from mmx_bench import tracking
from mmx_bench.config import default_data_dir, profile_tag
from mmx_bench.data.format import Dataset
from mmx_bench.report.tables import TABLE2_NETWORKS
from mmx_bench.sensors import CAMS_SHAPE, LIDAR_SHAPE

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Run
    from mlflow.models import ModelSignature

MODEL_NAME = "model"  # runs:/<id>/model
REGISTERED = TABLE2_NETWORKS  # the registry holds the networks the paper compares: Ours, BL, NG, SD


class SteeringModel(mlflow.pyfunc.PythonModel):
    """A trained network of the suite as a pyfunc model: ``{"cams": uint8 [B, 3, 3, 120, 192],
    "lidar": float32 [B, 2, 16, 450]}`` in (the raw batch; a disabled sensor reads zeros), steering
    ``float32 [B]`` out (+1 = maximal right)."""

    def load_context(self, context: mlflow.pyfunc.PythonModelContext) -> None:
        from mmx_bench.nets import create_network

        ck = torch.load(context.artifacts["weights"], map_location="cpu", weights_only=True)
        self.net = create_network(ck["meta"]["network"]).eval()
        self.net.load_state_dict(ck["state_dict"])

    # untyped on purpose: MLflow reads predict's type hints as a signature, and ours is given explicitly
    def predict(self, context, model_input, params=None):
        cams = torch.from_numpy(np.ascontiguousarray(model_input["cams"], dtype=np.uint8))
        lidar = torch.from_numpy(np.ascontiguousarray(model_input["lidar"], dtype=np.float32))
        with torch.no_grad():
            return self.net(cams, lidar).float().numpy()


def signature() -> ModelSignature:
    """The raw batch of docs/design.md section 1 as tensors, any batch size; the steering out."""
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    return ModelSignature(
        inputs=Schema([TensorSpec(np.dtype(np.uint8), (-1, *CAMS_SHAPE), "cams"),
                       TensorSpec(np.dtype(np.float32), (-1, *LIDAR_SHAPE), "lidar")]),
        outputs=Schema([TensorSpec(np.dtype(np.float32), (-1,), "steer")]))


def input_example(ds: Dataset | None) -> dict[str, np.ndarray]:
    """One raw test sample of the dataset (or zeros, every sensor disabled, when there is none)."""
    if ds is not None:
        test = ds.split("test")
        return {"cams": np.asarray(test.cams[:1]), "lidar": np.asarray(test.lidar[:1], dtype=np.float32)}
    return {"cams": np.zeros((1, *CAMS_SHAPE), np.uint8), "lidar": np.zeros((1, *LIDAR_SHAPE), np.float32)}


MODEL_TAG = "mmx.model"  # on a training run: the id of its logged model (MLflow 3: models:/<id>)


def log_model(run_id: str, weights: Path, example: dict[str, np.ndarray]) -> str:
    """Log ``weights`` (a finished stage's file) as the run's pyfunc model and return the model's id. The run
    is reopened for it and finished again (its end time moves; its metrics do not)."""
    import logging

    mlflow.set_tracking_uri(tracking.tracking_uri())
    logging.getLogger("mlflow.pyfunc").setLevel(logging.ERROR)  # the CloudPickle and validation notices
    mlflow.start_run(run_id=run_id)
    try:
        info = mlflow.pyfunc.log_model(name=MODEL_NAME, python_model=SteeringModel(),
                                       artifacts={"weights": str(weights)}, signature=signature(),
                                       input_example=example,
                                       pip_requirements=[f"torch=={torch.__version__.split('+')[0]}", "numpy"])
        mlflow.set_tag(MODEL_TAG, info.model_id)
    finally:
        # the training run had FINISHED; a model that failed to log (or Ctrl-C) does not make it FAILED
        mlflow.end_run("FINISHED")
    return info.model_id


def refinish_reopened(c: MlflowClient, profile: str, tag: str) -> list[str]:
    """Training runs that a killed ``register`` left open (RUNNING: no report reads them) are FINISHED
    again when their stage's file names them: make writes that file only after the run FINISHED."""
    from mmx_bench.train.checkpoints import final_meta, stage_paths

    fixed = []
    where = f"tags.`mmx.kind` = 'train' AND tags.`mmx.profile` = '{tag}'"
    for r in tracking.find_runs(c, tracking.experiment_name(profile), where, ("RUNNING",)):
        stage, seed = r.data.params.get("stage"), r.data.tags.get("mmx.seed", "")  # the stage's own name
        if not stage or not seed.isdigit():
            continue  # not a stage's run as the suite opens one
        final = stage_paths(tag, int(seed)).final(stage)
        if final.is_file() and final_meta(final).get("run_id") == r.info.run_id:
            c.set_terminated(r.info.run_id, "FINISHED")
            fixed.append(r.info.run_id)
    return fixed


def register_version(c: MlflowClient, run: Run, model_id: str, name: str) -> str:
    """Register the run's model as a version of ``name`` (once per run); returns the version."""
    from mlflow.exceptions import MlflowException

    try:
        c.get_registered_model(name)
    except MlflowException:
        c.create_registered_model(name, description="The suite's final networks, one version per seed (mmx-bench).")
    for v in c.search_model_versions(f"name = '{name}'"):
        if v.run_id == run.info.run_id:
            return str(v.version)
    v = c.create_model_version(name, f"models:/{model_id}", run_id=run.info.run_id, model_id=model_id)
    tags = {"mmx.seed": run.data.tags["mmx.seed"], "mmx.dataset": run.data.tags["mmx.dataset"],
            **{k: f"{val:.6g}" for k, val in run.data.metrics.items() if k.startswith("test_mse")}}
    for k, val in tags.items():
        c.set_model_version_tag(name, v.version, k, val)
    return str(v.version)


def register(profile: str, seeds: list[int] | None, data: Path | None) -> list[str]:
    """Give every finished training run of a steering network (the profile's dataset, ``seeds``) its model
    and register the final networks; returns one line per run, for the log."""
    import tempfile

    from mmx_bench.data.format import open_dataset
    from mmx_bench.nets import list_networks
    from mmx_bench.report.tables import load_runs

    tracking.check_tracking_uri()
    ds = open_dataset(data if data is not None else default_data_dir(profile))
    tag = profile_tag(profile, data)
    c = tracking.client()
    for rid in refinish_reopened(c, profile, tag):
        print(f"register: run {rid} was left open by an interrupted register: FINISHED again", flush=True)
    idx = load_runs(profile, tag, ds.fingerprint, seeds)
    example = input_example(ds)
    lines = []
    for (network, seed), run in sorted(idx.runs.items()):
        if network not in list_networks():
            continue  # the gates: parts of MMEN, no steering of their own
        rid = run.info.run_id
        model_id = run.data.tags.get(MODEL_TAG)
        if model_id is None:
            with tempfile.TemporaryDirectory() as tmp:
                model_id = log_model(rid, Path(tracking.download_artifact(rid, "weights.pt", tmp)), example)
        line = f"{network} seed {seed}: runs:/{rid}/{MODEL_NAME}"
        if network in REGISTERED:
            name = f"mmx-{tag}-{network}"
            line += f", registered as {name} version {register_version(c, run, model_id, name)}"
        lines.append(line)
    if not lines:
        raise tracking.TrackingError(f"register: no finished training run of profile {tag!r} on dataset "
                                     f"{ds.fingerprint[:16]}; train first (make matrix)")
    return lines
