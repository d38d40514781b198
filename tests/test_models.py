"""Trained networks as MLflow models: pyfunc in, the network's own forward out, and the registry."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from mmx_bench import models, tracking
from mmx_bench.nets import create_network
from mmx_bench.train.checkpoints import save_final


@pytest.fixture
def store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    return uri


def _fresh(tmp_path: Path) -> str:
    """A new folder for a downloaded model: without ``dst_path`` MLflow downloads into a temporary folder
    that it never removes (12 MB a load)."""
    return tempfile.mkdtemp(dir=tmp_path)


def _trained_run(c, tmp_path: Path, network: str) -> tuple[str, torch.nn.Module, Path]:
    """A finished 'training run' of ``network`` with random weights, as a stage leaves it."""
    torch.manual_seed(0)
    net = create_network(network).eval()
    weights = tmp_path / f"{network}.pt"
    save_final(weights, net, {"network": network, "dataset": "d" * 64, "arch": "-", "seed": 0})
    exp = tracking.experiment_id(c, "mmx-test")
    tags = {"mmx.kind": "train", "mmx.network": network, "mmx.seed": "0", "mmx.dataset": "d" * 64}
    run = c.create_run(exp, tags=tags)
    c.log_metric(run.info.run_id, "test_mse_case0", 0.25)
    c.log_artifact(run.info.run_id, str(weights))
    c.set_terminated(run.info.run_id, "FINISHED")
    return run.info.run_id, net, weights


@pytest.mark.parametrize("network", ["mmen", "sensor_dropout"])
def test_a_logged_model_predicts_what_the_network_does(store: str, tmp_path: Path, network: str) -> None:
    import mlflow

    c = tracking.client(store)
    rid, net, weights = _trained_run(c, tmp_path, network)
    model_id = models.log_model(rid, weights, models.input_example(None))
    g = torch.Generator().manual_seed(1)
    x = {"cams": torch.randint(0, 256, (4, 3, 3, 120, 192), dtype=torch.uint8, generator=g).numpy(),
         "lidar": torch.rand(4, 2, 16, 450, generator=g).numpy()}
    x["cams"][1, :2] = 0  # two cameras disabled: MMEN may route this sample elsewhere
    with torch.no_grad():
        want = net(torch.from_numpy(x["cams"]), torch.from_numpy(x["lidar"])).numpy()
    got = mlflow.pyfunc.load_model(f"runs:/{rid}/{models.MODEL_NAME}", dst_path=_fresh(tmp_path)).predict(x)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert c.get_run(rid).data.tags[models.MODEL_TAG] == model_id and c.get_run(rid).info.status == "FINISHED"
    model = mlflow.pyfunc.load_model(f"runs:/{rid}/{models.MODEL_NAME}", dst_path=_fresh(tmp_path))
    with pytest.raises(Exception, match=r"(?i)type"):  # the signature refuses float cameras
        model.predict({**x, "cams": x["cams"].astype(np.float32)})


def test_registering_twice_adds_one_version_with_the_runs_metrics(store: str, tmp_path: Path) -> None:
    import mlflow

    c = tracking.client(store)
    rid, net, weights = _trained_run(c, tmp_path, "baseline")
    model_id = models.log_model(rid, weights, models.input_example(None))
    run = c.get_run(rid)
    assert models.register_version(c, run, model_id, "mmx-test-baseline") == "1"
    assert models.register_version(c, run, model_id, "mmx-test-baseline") == "1"
    v = c.get_model_version("mmx-test-baseline", "1")
    assert v.tags["test_mse_case0"] == "0.25" and v.tags["mmx.dataset"] == "d" * 64
    x = models.input_example(None)
    with torch.no_grad():
        want = net(torch.from_numpy(x["cams"]), torch.from_numpy(x["lidar"])).numpy()
    got = mlflow.pyfunc.load_model("models:/mmx-test-baseline/1", dst_path=_fresh(tmp_path)).predict(x)
    np.testing.assert_allclose(got, want, rtol=1e-5)
