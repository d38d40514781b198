"""Fig. 5-7 from the per-sample test predictions that the stage runs logged to MLflow.

Each figure is written under ``<out>/figures/`` and logged as an artifact of the run it
shows (the s13 run for Fig. 5, the s21_case5 run for Fig. 6, the s3 run for Fig. 7).
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd

from mmx_bench import tracking
from mmx_bench.io import atomic_write_bytes
from mmx_bench.report.tables import IncompleteTable, RunIndex
from mmx_bench.sensors import FAILURE_CASES, SENSOR_NAMES, WINDOW_NAMES

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from mlflow.entities import Run

N_FRAMES = 250  # "Only the first 250 test frames are shown here due to the space limitation."
SENSOR_COLORS = {"left": "tab:blue", "center": "tab:green", "right": "tab:orange", "lidar": "tab:purple"}


def predictions(run: Run) -> pd.DataFrame:
    """The run's per-sample test outputs (downloaded once per run and process)."""
    return _predictions(run.info.run_id).copy()


@functools.lru_cache(maxsize=64)
def _predictions(run_id: str) -> pd.DataFrame:
    with tempfile.TemporaryDirectory() as d:
        return pd.read_csv(tracking.download_artifact(run_id, "predictions_test.csv", d))


def save_figure(fig: Figure, path: Path, run: Run | None) -> Path:
    with tempfile.NamedTemporaryFile(suffix=".png") as f:
        fig.savefig(f.name, dpi=110, bbox_inches="tight")
        atomic_write_bytes(path, Path(f.name).read_bytes())
    plt.close(fig)
    tracking.client().log_artifact(run.info.run_id, str(path), "figures")
    return path


def _case(df: pd.DataFrame, case: int) -> pd.DataFrame:
    return df[df["case"] == case].sort_values("index").head(N_FRAMES)


def fig5(idx: RunIndex, out: Path, seed: int) -> Path:
    s11, s13 = idx.runs[("s11", seed)], idx.runs[("lidar_gating", seed)]
    a, b = _case(predictions(s11), 0), _case(predictions(s13), 0)
    fig, (top, bot) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for j, name in enumerate(WINDOW_NAMES):
        top.plot(a["index"], a[f"gate_{j}"], lw=1, label=name)
    top.set_ylabel("gate output (s11)")
    top.legend(ncol=5, fontsize=8, loc="upper right")
    top.set_title("Fig. 5: LiDAR window gate (step 1.1, top); LiDAR with gating (step 1.3, bottom)")
    bot.plot(b["index"], b["steer"], "k", lw=1, label="actual")
    bot.plot(b["index"], b["pred"], "tab:blue", lw=1, label="predicted")
    bot.plot(b["index"], b["g_l"], "r", lw=1, label="LiDAR gate g_L")
    bot.set_xlabel("test frame")
    bot.set_ylabel("steering / g_L")
    bot.legend(ncol=3, fontsize=8, loc="upper right")
    return save_figure(fig, out / "fig5_lidar_gating.png", s13)


def fig6(idx: RunIndex, out: Path, seed: int) -> Path:
    fig, axes = plt.subplots(len(FAILURE_CASES) + 1, 1, figsize=(10, 10), sharex=True)
    last = None
    for ax, c in zip(axes, FAILURE_CASES, strict=False):
        run = idx.runs[(f"s21_case{c}", seed)]
        df = _case(predictions(run), c)
        for j, name in enumerate(SENSOR_NAMES):
            ax.plot(df["index"], df[f"gate_{j}"], lw=1, color=SENSOR_COLORS[name], label=name)
        ax.set_ylabel(f"case ({c})")
        last = (run, df)
    axes[0].legend(ncol=4, fontsize=8, loc="upper right")
    axes[0].set_title("Fig. 6: gate outputs of the five step-2.1 networks (top); predictions of the 5th (bottom)")
    run, df = last
    axes[-1].plot(df["index"], df["steer"], "k", lw=1, label="actual")
    axes[-1].plot(df["index"], df["pred"], "tab:blue", lw=1, label="predicted")
    axes[-1].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("test frame")
    return save_figure(fig, out / "fig6_sensor_gates.png", run)


def fig7(idx: RunIndex, out: Path, seed: int) -> Path:
    run = idx.runs[("mmen", seed)]
    all_df = predictions(run)
    fig, axes = plt.subplots(len(FAILURE_CASES), 1, figsize=(10, 9), sharex=True)
    for ax, c in zip(axes, FAILURE_CASES, strict=True):
        df = _case(all_df, c)
        x, route = df["index"].to_numpy(), df["route"].to_numpy().astype(int)
        for j, name in enumerate(SENSOR_NAMES):  # shaded bands: the main gate's selection
            ax.fill_between(x, -1, 1, where=route == j, step="mid", color=SENSOR_COLORS[name], alpha=0.18,
                            label=name, lw=0)
        ax.plot(x, df["steer"], "k", lw=1, label="actual")
        ax.plot(x, df["pred"], "tab:red", lw=1, label="predicted")
        ax.set_ylim(-1.05, 1.05)
        ax.set_ylabel(f"case ({c})")
    axes[0].legend(ncol=6, fontsize=8, loc="upper right")
    axes[0].set_title("Fig. 7: MMEN per failure case; shading shows the main gate's selection")
    axes[-1].set_xlabel("test frame")
    return save_figure(fig, out / "fig7_mmen.png", run)


def figures(idx: RunIndex, out: Path) -> list[Path]:
    need = ["s11", "lidar_gating", *(f"s21_case{c}" for c in FAILURE_CASES), "mmen"]
    seed = idx.common_seed(need)
    if seed is None:
        missing = [n for n in need if not idx.seeds(n)]
        raise IncompleteTable(f"figures need finished runs of one seed for each of {', '.join(need)}; "
                              f"missing: {', '.join(missing) or 'a seed they all share'}")
    out = out / "figures"
    return [fig5(idx, out, seed), fig6(idx, out, seed), fig7(idx, out, seed)]
