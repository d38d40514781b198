"""Is the dataset fit for the paper's comparison? docs/design.md section 8's bands, measured.

Only the reference networks may calibrate the simulator: ``lidar_only``, ``single_camera``,
``three_cameras`` (the matrix), the fixed-window LiDAR experts (diagnosis stage
``windows``) and a baseline trained on clean data (check ``baseline_clean``); never MMEN,
BL, NG or SD, which are what the suite tests. The steering histogram and the bins come
from the dataset itself. The schedule rows compare each reference network trained with
twice the profile's epochs (checks ``*_2x``) with its seed spread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmx_bench.data.bins import PAPER_BIN_PERCENT, STEER_BINS, bin_counts, distance_from_paper
from mmx_bench.data.format import Dataset
from mmx_bench.io import fmt, markdown_table, write_all
from mmx_bench.report import verdicts
from mmx_bench.report.tables import RunIndex, csv_text, finish, provenance, stat
from mmx_bench.sensors import FAILURE_CASES

# (network or stage in MLflow, metric): what each reference reports as its test MSE
REFERENCES = {
    "lidar_only": ("lidar_only", "test_mse_case0"),
    "single_camera": ("single_camera", "test_mse_case0"),
    "three_cameras": ("three_cameras", "test_mse_case0"),
    "best_window": ("windows", "test_mse_window_chosen"),  # the window with the lowest val MSE, not test
}
SCHEDULE_FACTOR = 2  # the checks <stage>_2x train with this many times the profile's epochs


@dataclass(frozen=True)
class Row:
    id: str  # the csv's ``property``
    property: str  # what the markdown says
    paper: float  # nan where the paper has no number
    low: float
    high: float
    measured: float
    n_seeds: int
    note: str

    @property
    def ok(self) -> str:
        if math.isnan(self.measured):
            return "missing"
        if math.isnan(self.high):
            return "n/a"  # a band that needs a seed spread, with one seed
        return "yes" if self.low <= self.measured <= self.high else "no"


def _ratio(idx: RunIndex, a: str, b: str, note: str) -> tuple[float, int, str]:
    """Mean test MSE of ``a`` over that of ``b``, on the seeds both have; ``note`` with each seed's own ratio,
    so a reader sees how far one seed's luck moves the measured value against its band."""
    pa, pb = idx.by_seed(*REFERENCES[a]), idx.by_seed(*REFERENCES[b])
    seeds = sorted(set(pa) & set(pb))
    if not seeds:
        return math.nan, 0, note
    if len(seeds) > 1:
        note += "; per seed " + " / ".join(f"{pa[s] / pb[s]:.3g}" for s in seeds)
    return float(np.mean([pa[s] for s in seeds]) / np.mean([pb[s] for s in seeds])), len(seeds), note


def histogram_tv(ds: Dataset, split: str = "train") -> float:
    """Total variation distance between the split's steering histogram and the paper's 7 bins."""
    return distance_from_paper(np.asarray(ds.split(split).steer))


def fitness_rows(idx: RunIndex, ds: Dataset) -> list[Row]:
    rows = []
    nan, inf = math.nan, math.inf
    r, n, note = _ratio(idx, "single_camera", "three_cameras", "one 60-degree view vs three")
    rows.append(Row("single_over_three", "single_camera / three_cameras test MSE", 0.048 / 0.036, 1.15, 1.55, r, n,
                    note))
    r, n, note = _ratio(idx, "lidar_only", "single_camera", "LiDAR vs one camera")
    rows.append(Row("lidar_over_single", "lidar_only / single_camera test MSE", 0.020 / 0.048, 0.25, 0.65, r, n,
                    note))
    r, n, note = _ratio(idx, "best_window", "lidar_only", "the camera analogue is 1.33")
    rows.append(Row("best_window_over_lidar", "best fixed 60-degree LiDAR window (chosen on val) / lidar_only "
                    "test MSE", nan, 0.0, 1.55, r, n, note))
    rows.append(Row("histogram_tv", "steering histogram vs the paper's 7 bins (total variation, train)", nan, 0.0,
                    0.15, histogram_tv(ds), 0, "paper: " + " / ".join(f"{p:g}" for p in PAPER_BIN_PERCENT) + " %"))
    clean = idx.values("baseline_clean", "test_mse_case0")
    # a seed's worst case, NaN if any case is missing (max() would skip a NaN after the first)
    worst = [float(np.max([idx.runs[("baseline_clean", s)].data.metrics.get(f"test_mse_case{c}", nan)
                           for c in FAILURE_CASES])) for s in idx.seeds("baseline_clean")]
    ratio = float(np.mean(worst) / np.mean(clean)) if clean and worst else nan
    rows.append(Row("clean_baseline_worst_over_clean", "clean-trained baseline: worst failure case / clean test MSE",
                    nan, 1.3, inf, ratio, len(clean), "the failures must matter"))
    least = min(int(bin_counts(np.asarray(ds.split(s).steer)).min()) for s in ds.splits)
    rows.append(Row("fewest_frames_per_bin", "fewest frames in a steering bin (train, val, test)", nan, 1, inf,
                    float(least), 0, f"all {len(STEER_BINS)} bins populated in every split"))
    for name, (key, metric) in REFERENCES.items():
        # the longer schedule against the same seed's regular one; the band is the regular one's seed std
        d = verdicts.paired(idx.by_seed(f"{key}_2x", metric), idx.by_seed(key, metric)).diff
        spread = stat(idx.values(key, metric)).std
        rows.append(Row(f"schedule_x{SCHEDULE_FACTOR}_{name}",
                        f"change of {name}'s test MSE with {SCHEDULE_FACTOR}x the epochs (same seeds)", nan, 0.0,
                        spread, abs(d.mean) if d.n else nan, d.n,
                        "band: its std over seeds" if not math.isnan(spread) else "needs >= 2 seeds for a spread"))
    return rows




def fitness_table(idx: RunIndex, ds: Dataset, out: Path, profile_tag: str) -> list[Path]:
    """``<out>/fitness.{csv,md}``; raises :class:`IncompleteTable` (after writing) if a cell has no run."""
    rows = fitness_rows(idx, ds)
    paths = [out / "fitness.csv", out / "fitness.md"]
    csv_doc = csv_text(["property", "paper", "band_low", "band_high", "measured", "ok", "n_seeds"],
                       [[r.id, r.paper, float(r.low), float(r.high), r.measured, r.ok, r.n_seeds] for r in rows])
    missing = [r.property for r in rows if r.ok == "missing"]
    failing = [r.property for r in rows if r.ok == "no"]
    unjudged = [r.property for r in rows if r.ok == "n/a"]
    verdict = ("**Every property is inside its band.**" if not missing and not failing and not unjudged else
               f"**Outside its band:** {'; '.join(failing) or 'none'}." + (
                   f" **Missing:** {'; '.join(missing)}." if missing else "") + (
                   f" **Not judged** (its band is a seed spread: run SEEDS=\"0 1 2\"): {'; '.join(unjudged)}."
                   if unjudged else ""))
    md = ("# Fitness of the data for the comparison (`make fitness`)\n\n" + provenance(idx, profile_tag, ds.fingerprint)
          + "\ndocs/design.md section 8: the reference networks only (never MMEN, BL, NG or SD), trained with the "
            "profile's schedule; ratios of the mean test MSE over seeds. The histogram and the bins come from "
            "the dataset.\n\n" + verdict + "\n\n"
          + markdown_table(("property", "paper", "band", "measured", "ok", "seeds", "note"),
                           [(r.property, fmt(r.paper, ".3g"), f"{fmt(r.low, '.3g')} - {fmt(r.high, '.3g')}",
                             fmt(r.measured, ".3g"), r.ok, r.n_seeds or "-", r.note) for r in rows], "lrcrccl"))
    write_all(dict(zip(paths, (csv_doc, md), strict=True)))  # all or none
    return finish("fitness", paths, missing)
