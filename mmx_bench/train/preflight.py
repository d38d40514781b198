"""What ``mmx-bench train`` checks before it imports the training stack (Lightning, MLflow, the
networks: about ten seconds on a 2-core machine): a known profile and stage, a reachable store and a
dataset that validates. A bad request is refused in a second, in one line, with nothing written
but the dataset's verified mark."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mmx_bench import tracking
from mmx_bench.config import Profile, StageConfig, default_data_dir, load_profile, load_stage, runs_root
from mmx_bench.data.format import Dataset


@dataclass(frozen=True)
class StageRequest:
    profile: Profile
    cfg: StageConfig
    uri: str  # the MLflow store, checked reachable and writable
    data_path: Path
    ds: Dataset  # verified: manifest, files, dtypes, shapes, value ranges, content hashes


def open_request(stage: str, profile_name: str, data_dir: Path | None) -> StageRequest:
    """Refuse an unknown profile or stage, an unreachable store, or a dataset that does not validate."""
    from mmx_bench.data.validate import verified_dataset

    profile = load_profile(profile_name)
    cfg = load_stage(stage)
    uri = tracking.check_tracking_uri()
    data_path = Path(data_dir) if data_dir is not None else default_data_dir(profile_name)
    # a full scan the first time only; then the files' sizes and times against the verified mark
    ds = verified_dataset(data_path, runs_root() / ".verified")
    return StageRequest(profile, cfg, uri, data_path, ds)
