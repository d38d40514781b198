"""The calibration record's table (docs/calibration.md) from the probes' fitness.csv files.

    python experiments/calibration/summary.py results/calibration

One row per probe folder (``cpu-<probe>``): its SimConfig changes (from the dataset's manifest)
and each section-8 property's measured value, marked where it is outside its band.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from mmx_bench.config import data_root

# The simulator's settings before the calibration (SIM_VERSION 2), which the probes change.
BEFORE = {"look_ahead_scale": 1.0, "swerve_every_s": 7.0, "offset_tolerance_m": 0.0, "lag_s": 0.3, "width_lo": 1.5,
          "width_hi": 3.0, "leg_lo": 5.0, "leg_hi": 16.0, "saturate_above": 0.9, "steer_trim": 0.0}

SHOWN = ("single_over_three", "lidar_over_single", "best_window_over_lidar", "histogram_tv")


def changes(probe: str) -> str:
    manifest = data_root() / "probes" / probe / "manifest.json"
    if not manifest.is_file():
        return "?"
    sim = json.loads(manifest.read_text())["source"]["config"].get("sim", {})
    diff = [f"{k}={v:g}" for k, v in sim.items() if BEFORE.get(k) != v]
    return ", ".join(diff) or "the settings before calibration"


def main(root: str) -> None:
    print("| probe | settings (SimConfig) | seeds | " + " | ".join(SHOWN) + " |")
    print("| --- | --- | ---: |" + " ---: |" * len(SHOWN))
    for path in sorted(Path(root).glob("cpu-*/fitness.csv")):
        probe = path.parent.name.removeprefix("cpu-")
        rows = {r["property"]: r for r in csv.DictReader(path.open())}
        cells = []
        for p in SHOWN:
            r = rows.get(p)
            if r is None or not r["measured"]:
                cells.append("-")
                continue
            cells.append(f"{float(r['measured']):.3g}" + (" (out)" if r["ok"] == "no" else ""))
        seeds = next((rows[p]["n_seeds"] for p in SHOWN[:2] if p in rows and rows[p]["n_seeds"] != "0"), "?")
        print(f"| {probe} | {changes(probe)} | {seeds} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/calibration")
