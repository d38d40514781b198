"""The robustness table and figure (``make robustness``), from the MLflow runs of ``mmx.kind = robustness``.

Each (network, seed) has one run with its clean and corrupted test MSEs (``mmx_bench/robust/run.py``).
A row of robustness.csv is one network, corruption and severity, its MSE the mean over seeds. The
measures are MultiCorrupt's (Beemelmanns et al., 2024), written for a metric where lower is better by
taking 1 / MSE as the score:

- resistance ability RA = clean MSE / corrupted MSE (1: unharmed; 0.5: the error doubled);
- relative resistance ability against the baseline, RRA = baseline's MSE / this network's MSE - 1 at
  one severity (> 0: more accurate than BL under the same corruption), and over the severities
  RRA_c = sum_s (1 / MSE_s) / sum_s (1 / MSE_baseline,s) - 1, as MultiCorrupt sums its score.

robustness.md gives RA averaged over the severities per network and corruption (and mRA, its mean over
the corruptions), RRA_c, and the share of test samples MMEN's gate routes to each sensor.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mmx_bench.io import fmt, markdown_table, write_all
from mmx_bench.report.tables import RunIndex, banner, csv_text, finish, provenance
from mmx_bench.robust.corruptions import CORRUPTIONS, SCALES, SEVERITIES, sensor
from mmx_bench.robust.run import robustness_networks
from mmx_bench.sensors import SENSOR_NAMES

COLUMNS = ["network", "corruption", "severity", "mse", "ra", "rra"]
BASELINE = "baseline"


def mean_metric(idx: RunIndex, network: str, metric: str) -> float:
    """``metric`` averaged over ``network``'s seeds; NaN without a run that has it."""
    v = idx.values(network, metric)
    return float(np.mean(v)) if v else math.nan


def mse(idx: RunIndex, network: str, corruption: str, severity: int) -> float:
    return mean_metric(idx, network, f"mse_{corruption}_s{severity}")


def rows(idx: RunIndex, networks: list[str]) -> list[list[object]]:
    """The rows of robustness.csv (NaN where a run is missing)."""
    out = []
    for n in networks:
        clean = mean_metric(idx, n, "mse_clean")
        for c in CORRUPTIONS:
            for s in SEVERITIES:
                m = mse(idx, n, c, s)
                out.append([n, c, s, m, _div(clean, m), _div(mse(idx, BASELINE, c, s), m) - 1.0])
    return out


def ra_mean(idx: RunIndex, network: str, corruption: str) -> float:
    """RA_c: RA averaged over the severities."""
    clean = mean_metric(idx, network, "mse_clean")
    return float(np.mean([_div(clean, mse(idx, network, corruption, s)) for s in SEVERITIES]))


def rra(idx: RunIndex, network: str, corruption: str) -> float:
    """RRA_c against the baseline: the summed scores (1 / MSE) over the severities, relative."""
    score = sum(_div(1.0, mse(idx, network, corruption, s)) for s in SEVERITIES)
    return _div(score, sum(_div(1.0, mse(idx, BASELINE, corruption, s)) for s in SEVERITIES)) - 1.0


def robustness_table(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    """robustness.csv, robustness.md and figures/robustness.png."""
    networks = robustness_networks()
    table = rows(idx, networks)
    missing = [n if not idx.seeds(n) else f"{n} {c}" for n in networks for c in CORRUPTIONS
               if any(math.isnan(r[3]) for r in table if r[:2] == [n, c])]
    missing = list(dict.fromkeys(missing))  # a network without any run is named once
    corr = list(CORRUPTIONS)
    # one row per corruption, one column per network: the networks side by side, mRA and mRRA at the foot
    ra = {n: [ra_mean(idx, n, c) for c in corr] for n in networks}
    rr = {n: [rra(idx, n, c) for c in corr] for n in networks}
    mra = {n: float(np.mean(ra[n])) for n in networks}
    ra_rows = [["clean MSE", "", *(fmt(mean_metric(idx, n, "mse_clean"), ".4f", "missing") for n in networks)]]
    ra_rows += [[c, sensor(c), *(fmt(ra[n][i], '.3f', 'missing') for n in networks)] for i, c in enumerate(corr)]
    rra_rows = [[c, sensor(c), *(fmt(rr[n][i], '+.3f', 'missing') for n in networks)] for i, c in enumerate(corr)]
    # the means per degraded sensor too: a single-modality network has RA 1 under the other sensor's corruptions
    for which in ("camera", "lidar", ""):
        pick = [i for i, c in enumerate(corr) if sensor(c) == which or not which]
        mean_ra = {n: float(np.mean([ra[n][i] for i in pick])) for n in networks}
        mean_rr = {n: float(np.mean([rr[n][i] for i in pick])) for n in networks}
        ra_rows.append([f"**mRA**{f' ({which})' if which else ''}", "",
                        *(f"**{fmt(mean_ra[n], '.3f', 'missing')}**" for n in networks)])
        rra_rows.append([f"**mRRA**{f' ({which})' if which else ''}", "",
                         *(f"**{fmt(mean_rr[n], '+.3f', 'missing')}**" for n in networks)])
    ranked = sorted((n for n in networks if not math.isnan(mra[n])), key=mra.get, reverse=True)
    seeds = sorted({s for n in networks for s in idx.seeds(n)})
    scales = [[c, SCALES[c][0], SCALES[c][1], " / ".join(f"{v:g}" for v in SCALES[c][2])] for c in corr]
    md = ("# Robustness beyond zeroed sensors (`make robustness`)\n\n" + provenance(idx, profile_tag, fingerprint)
          + banner(missing, "robustness ")
          + f"\nEvery network on {_samples(idx)} of the test split, clean and under each corruption at severities "
            f"1-5, seeds {', '.join(map(str, seeds)) or '-'} (MSE: the mean over seeds). The corruptions are seeded "
            "per sample, so every network sees the same corrupted bytes; camera corruptions act on all three cameras, "
            "LiDAR ones on the whole scan (docs/design.md section 8c).\n\n"
          + markdown_table(("corruption", "sensor", "level", "severities 1-5"), scales, "llll")
          + "\n## Resistance ability, averaged over severities\n\n"
            "RA = clean MSE / corrupted MSE (MultiCorrupt's, with 1 / MSE as the score): 1 is unharmed, 0.5 an "
            "error twice the clean one; a network that does not read the degraded sensor has RA 1. mRA: the mean over "
            "the camera corruptions, the LiDAR ones, and all.\n\n"
          + markdown_table(("corruption", "degrades", *networks), ra_rows, "ll" + "r" * len(networks))
          + "\nBy mRA over every corruption, most robust first: "
          + (", ".join(f"{n} {mra[n]:.3f}" for n in ranked) or "-") + ".\n"
          + "\n## Relative resistance ability against BL\n\n"
            "RRA_c = sum over severities of 1 / MSE, over the baseline's, - 1: above 0, more accurate than BL "
            "under that corruption. mRRA: the mean over the camera corruptions, the LiDAR ones, and all.\n\n"
          + markdown_table(("corruption", "degrades", *networks), rra_rows, "ll" + "r" * len(networks))
          + routing(idx))
    paths = [out / "robustness.csv", out / "robustness.md"]
    write_all({paths[0]: csv_text(COLUMNS, table), paths[1]: md})  # all or none
    paths += figure(idx, out, networks)
    return finish("robustness", paths, missing, "robustness ")


def routing(idx: RunIndex, network: str = "mmen") -> str:
    """MMEN's routes per corruption and severity: does its gate move away from a degraded sensor?"""
    def cell(key: str) -> str:
        shares = [mean_metric(idx, network, f"select_{key}_{s}") for s in SENSOR_NAMES]
        return "-" if any(math.isnan(v) for v in shares) else " / ".join(f"{100 * v:.0f}" for v in shares)

    if not idx.seeds(network):
        return ""
    body = [[c, sensor(c), cell("clean"), *(cell(f"{c}_s{s}") for s in SEVERITIES)] for c in CORRUPTIONS]
    return ("\n## MMEN's routes\n\nPercent of test samples its main gate sends to each sensor, "
            f"{' / '.join(SENSOR_NAMES)} (the cameras, then the LiDAR); a gate that moves away from a degraded "
            "sensor sends more to the LiDAR under a camera corruption and less under a LiDAR one.\n\n"
            + markdown_table(("corruption", "degrades", "clean", *(f"s{s}" for s in SEVERITIES)), body,
                             "ll" + "r" * (1 + len(SEVERITIES))))


def figure(idx: RunIndex, out: Path, networks: list[str]) -> list[Path]:
    """figures/robustness.png: MSE against severity (0 = clean), one panel per corruption, a line per network."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mmx_bench.report.figures import save_figure

    have = [n for n in networks if idx.seeds(n)]
    if not have:
        return []
    corr = list(CORRUPTIONS)
    cols = 4
    n_rows = math.ceil((len(corr) + 1) / cols)  # a spare panel for the legend
    fig, axes = plt.subplots(n_rows, cols, figsize=(3.4 * cols, 2.6 * n_rows), squeeze=False)
    x = [0, *SEVERITIES]
    for ax, c in zip(axes.flat, corr, strict=False):
        for n in have:
            ax.plot(x, [mean_metric(idx, n, "mse_clean"), *(mse(idx, n, c, s) for s in SEVERITIES)], marker=".",
                    label=n, lw=2.0 if n in ("mmen", BASELINE) else 1.0)
        ax.set_title(f"{c} ({sensor(c)})", fontsize=9)
        ax.set_xticks(x)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("test MSE")
    for ax in axes[-1]:
        ax.set_xlabel("severity (0: clean)")
    spare = list(axes.flat)[len(corr):]
    for ax in spare:
        ax.axis("off")
    spare[0].legend(*axes.flat[0].get_legend_handles_labels(), loc="center", fontsize=8)
    fig.suptitle("Test MSE under corruptions (mean over seeds)", fontsize=10)
    fig.tight_layout()
    key = next(((n, s) for n in ("mmen", *have) for s in idx.seeds(n)), None)
    return [save_figure(fig, out / "figures" / "robustness.png", idx.runs[key])]


def _samples(idx: RunIndex) -> str:
    """How many test samples the runs measured on (``robustness-net --test-samples``)."""
    n = sorted({int(m["test_samples"]) for r in idx.runs.values() if "test_samples" in (m := r.data.metrics)})
    if not n:
        return "the samples"
    return f"{n[0]} samples" if len(n) == 1 else f"{n[0]}-{n[-1]} samples (the runs differ: rerun them alike)"


def _div(a: float, b: float) -> float:
    """a / b, with a zero MSE giving inf (or NaN for 0 / 0) rather than an exception."""
    return a / b if b else (math.nan if a == 0 or math.isnan(a) else math.inf)


