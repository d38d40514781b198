"""The closed-loop table and figures (``make drive``), from the MLflow runs of ``mmx.kind = drive``.

Each (network, seed) has two runs, one per schedule family (``whole``: cases 0-5, ``mixed``). A row
pools a network's episodes over seeds: autonomy mean and std over every episode, interventions per
100 m over the distance they drove together, their collisions, their mean offset. Two questions
close the page, each judged by the one verdict rule: does MMEN drive with the most autonomy in
mixed episodes, and does the offline order (test MSE) predict the closed-loop one (Spearman's rho)?
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from mmx_bench import tracking
from mmx_bench.drive.run import drive_networks
from mmx_bench.drive.schedules import SCHEDULES
from mmx_bench.io import fmt, markdown_table, write_all
from mmx_bench.nets import network_spec
from mmx_bench.report import verdicts
from mmx_bench.report.tables import RunIndex, banner, csv_text, finish, provenance, stat
from mmx_bench.report.verdicts import Claim
from mmx_bench.sensors import CASES

if TYPE_CHECKING:
    from collections.abc import Callable

    from mmx_bench.sim.world import World

COLUMNS = ["network", "case", "autonomy_mean", "autonomy_std", "interventions_per_100m", "collisions",
           "mean_abs_offset_m", "episodes", "n_seeds"]


def _family(schedule: str) -> str:
    return "mixed" if schedule == "mixed" else "whole"


def cell(idx: RunIndex, network: str, schedule: str) -> dict[str, float] | None:
    """One row of drive.csv: ``network``'s episodes under ``schedule`` pooled over its seeds."""
    key = f"{network}@{_family(schedule)}"
    per = []
    for s in idx.seeds(key):
        m = idx.runs[(key, s)].data.metrics
        if f"episodes_{schedule}" in m:
            per.append({k: m[f"{k}_{schedule}"] for k in ("autonomy_mean", "autonomy_std", "episodes", "interventions",
                                                          "distance_m", "collisions", "mean_abs_offset_m")})
    if not per:
        return None
    n = np.array([p["episodes"] for p in per])
    mean = np.array([p["autonomy_mean"] for p in per])
    std = np.array([p["autonomy_std"] for p in per])
    pooled = float((n * mean).sum() / n.sum())
    var = float((n * (std**2 + mean**2)).sum() / n.sum() - pooled**2)
    dist = sum(p["distance_m"] for p in per)
    return {"autonomy_mean": pooled, "autonomy_std": math.sqrt(max(var, 0.0)),
            "interventions_per_100m": 100.0 * sum(p["interventions"] for p in per) / dist if dist else math.nan,
            "collisions": float(sum(p["collisions"] for p in per)),
            "mean_abs_offset_m": float(np.average([p["mean_abs_offset_m"] for p in per], weights=n)),
            "episodes": float(n.sum()), "n_seeds": float(len(per))}


def per_seed(idx: RunIndex, network: str, schedule: str, measure: str = "autonomy_mean") -> dict[int, float]:
    return idx.by_seed(f"{network}@{_family(schedule)}", f"{measure}_{schedule}")


# --- the two questions ---------------------------------------------------------------------
NOT_IN_PAPER = "- (not driven in the paper)"


def most_autonomous(idx: RunIndex, networks: list[str]) -> Claim:
    """MMEN's mixed-episode autonomy against every other network's, paired by seed: holds if MMEN is
    higher than each, contradicted if any is higher than MMEN. Its numbers are those of the rival that
    contradicts it, if one does, else of the closest (the paired difference whose interval reaches lowest)."""
    qid, text = "mmen_most_autonomous_mixed", "MMEN drives with the highest autonomy in mixed episodes"
    means = {n: float(np.mean(list(v.values()))) for n in networks if (v := per_seed(idx, n, "mixed"))}
    if "mmen" not in means or len(means) < 2:
        return Claim(qid, text, NOT_IN_PAPER, math.nan, math.nan, math.nan, verdicts.NOT_RESOLVED,
                        "no drive runs of MMEN and another network (make drive)")
    mmen = per_seed(idx, "mmen", "mixed")
    pairs = {n: verdicts.paired(mmen, per_seed(idx, n, "mixed")) for n in means if n != "mmen"}
    said = {n: verdicts.directional(q, +1) for n, q in pairs.items()}
    # the rival shown: one that contradicts the claim if any does, else the one whose interval reaches lowest
    rank = {n: (said[n] != verdicts.CONTRADICTED, q.diff.lo if not math.isnan(q.diff.lo) else math.inf)
            for n, q in pairs.items()}
    rival = min(pairs, key=rank.get)
    p = pairs[rival]
    order = ", ".join(f"{n} {means[n]:.3f}" for n in sorted(means, key=means.get, reverse=True))
    return Claim(qid, text, NOT_IN_PAPER, p.diff.mean, p.diff.lo, p.diff.hi, verdicts.all_of(list(said.values())),
                    f"highest: {max(means, key=means.get)}; MMEN - {rival} "
                    f"({'higher than MMEN' if said[rival] == verdicts.CONTRADICTED else 'the closest rival'}) = "
                    f"{p.diff.mean:+.3f} "
                    f"paired over {p.seeds} seed(s); autonomy of all: {order}")


def offline_vs_closed_loop(idx: RunIndex, networks: list[str]) -> Claim:
    """Within each whole-episode case, Spearman's rho between the networks' -(offline test MSE) and their
    autonomy, averaged over the cases with at least three networks that have both (case 0: every
    network; cases 1-5: the multimodal ones), per seed; it holds when the interval over seeds lies
    above 0. Ranking within a case keeps the cases' own difficulty out of it."""
    qid = "offline_order_predicts_driving"
    text = "The offline test-MSE order of the networks predicts their closed-loop autonomy order"
    rhos: dict[int, float] = {}
    for s in sorted({s for n in networks for s in idx.seeds(f"{n}@whole")}):
        per_case = []
        for c in CASES:
            pairs = []
            for n in networks:
                run, drive = idx.runs.get((n, s)), idx.runs.get((f"{n}@whole", s))
                mse = run.data.metrics.get(f"test_mse_case{c}") if run is not None else None
                auto = drive.data.metrics.get(f"autonomy_mean_case{c}") if drive is not None else None
                if mse is not None and auto is not None:
                    pairs.append((-mse, auto))
            rho = spearman(pairs)
            if rho is not None:
                per_case.append(rho)
        if per_case:
            rhos[s] = float(np.mean(per_case))
    if not rhos:
        return Claim(qid, text, NOT_IN_PAPER, math.nan, math.nan, math.nan, verdicts.NOT_RESOLVED,
                        "no seed has training and drive runs of three networks in one case (make drive)")
    st = stat(list(rhos.values()))
    return Claim(qid, text, NOT_IN_PAPER, st.mean, st.lo, st.hi, verdicts.above(st, 0.0),
                    f"Spearman's rho between -(offline test MSE) and whole-episode autonomy, within each case and "
                    f"averaged over cases: {st.cell(3)} over {st.n} seed(s); per seed "
                    + ", ".join(f"{s}: {r:.3f}" for s, r in rhos.items()))


def spearman(pairs: list[tuple[float, float]]) -> float | None:
    """Spearman's rho of (a, b) pairs (average ranks for ties); None with fewer than 3 pairs or no spread."""
    if len(pairs) < 3:
        return None
    r = pd.DataFrame(pairs).rank()
    if r[0].std() == 0 or r[1].std() == 0:
        return None
    return float(np.corrcoef(r[0], r[1])[0, 1])


# --- the table and figures -----------------------------------------------------------------
def drive_table(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str,
                world_of: Callable[[int], World]) -> list[Path]:
    """drive.csv, drive.md and the two figures; ``world_of(map_index)`` gives a test map's World."""
    networks = drive_networks()
    rows, missing = [], []
    for n in networks:
        for sch in SCHEDULES:
            c = cell(idx, n, sch)
            if c is None:
                missing.append(f"{n} {sch}")
                c = dict.fromkeys(COLUMNS[2:], math.nan)
            rows.append([n, sch, *(c[k] for k in COLUMNS[2:])])
    paths = [out / "drive.csv", out / "drive.md"]
    csv_doc = csv_text(COLUMNS, rows)
    table = pd.DataFrame(rows, columns=COLUMNS)
    wide = []
    for n in networks:
        r = table[table.network == n].set_index("case")
        wide.append([n, *(_pm(r.loc[s, "autonomy_mean"], r.loc[s, "autonomy_std"]) for s in SCHEDULES)])
    mixed = table[table.case == "mixed"].set_index("network")
    speed = {n: [idx.runs[(f"{n}@mixed", s)].data.metrics.get("steps_per_s", math.nan)
                 for s in idx.seeds(f"{n}@mixed")] for n in networks}
    detail = [[n, fmt(mixed.loc[n, "interventions_per_100m"], ".2f"), fmt(mixed.loc[n, "collisions"], ".0f"),
               fmt(mixed.loc[n, "mean_abs_offset_m"], ".3f"), fmt(mixed.loc[n, "episodes"], ".0f"),
               fmt(float(np.median(speed[n])) if speed[n] else math.nan, ".0f")] for n in networks]
    questions = [most_autonomous(idx, networks), offline_vs_closed_loop(idx, networks)]
    any_run = next((r for (k, _), r in idx.runs.items() if "@" in k), None)
    params = any_run.data.params if any_run is not None else {}
    md = ("# Closed-loop driving under sensor failures (`make drive`)\n\n" + provenance(idx, profile_tag, fingerprint)
          + banner(missing, "drive ")
          + "\nEvery network steers the simulated truck at 5 Hz on the test maps (which no network trained on), "
            "from the same seeded starts, with the sensors rendered at the truck's actual pose; the failure "
            "masks of the offline cases are applied to what it sees. When the truck comes within "
            f"{params.get('drive.clearance_m', '?')} m of a wall, heads more than "
            f"{params.get('drive.heading_limit_deg', '?')} degrees off the path or answers with a non-finite "
            "command, the expert puts it back on its path and drives "
            f"{params.get('drive.takeover_s', '?')} s (an intervention). Autonomy = 1 - interventions x "
            "takeover time / duration (PilotNet), mean ± std over episodes and seeds.\n\n"
          + "## Autonomy per failure schedule\n\n"
          + "case0 .. case5: one case for the whole episode; mixed: a new case every "
            f"{params.get('drive.mixed_lo_s', '?')}-{params.get('drive.mixed_hi_s', '?')} s.\n\n"
          + markdown_table(("network", *SCHEDULES), wide, "l" + "r" * len(SCHEDULES))
          + "\n## Mixed episodes\n\n"
          + markdown_table(("network", "interventions / 100 m", "collisions", "mean abs offset (m)", "episodes",
                            "steps/s (median over seeds)"), detail, "lrrrrr")
          + "\n## Two questions\n\n"
          + markdown_table(("question", "verdict", "numbers"), [(q.text, f"**{q.verdict}**", q.detail)
                                                               for q in questions], "lll"))
    write_all(dict(zip(paths, (csv_doc, md), strict=True)))  # all or none
    paths += figures(idx, out, world_of)
    return finish("drive", paths, missing, "drive ")


def _pm(mean: float, std: float) -> str:
    return "missing" if math.isnan(mean) else f"{mean:.3f} ± {std:.3f}"






def _load_npz(idx: RunIndex, network: str, seed: int) -> dict[str, np.ndarray]:
    with tempfile.TemporaryDirectory() as tmp:
        path = tracking.download_artifact(idx.runs[(f"{network}@mixed", seed)].info.run_id, "episodes_mixed.npz", tmp)
        with np.load(path) as z:
            return {k: z[k] for k in z.files}


def figures(idx: RunIndex, out: Path, world_of: Callable[[int], World]) -> list[Path]:
    """figures/drive_trajectories.png (the first mixed episode, every network) and figures/drive_mmen_gate.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mmx_bench.drive.plots import episode, plot_gate, plot_trajectory
    from mmx_bench.report.figures import save_figure

    networks = [n for n in drive_networks() if idx.seeds(f"{n}@mixed")]
    seed = idx.common_seed([f"{n}@mixed" for n in networks])
    if seed is None:
        return []
    logs = {n: _load_npz(idx, n, seed) for n in networks}
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    cols = min(4, len(networks))
    rows = math.ceil(len(networks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), squeeze=False)
    world = world_of(int(logs[networks[0]]["map_index"][0]))
    for ax, n in zip(axes.flat, networks, strict=False):
        ep = episode(logs[n], 0)
        plot_trajectory(ax, world, ep, f"{network_spec(n).id}: {int(ep['intervention'].sum())} interventions")
    for ax in list(axes.flat)[len(networks):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6, loc="best", markerscale=2)
    fig.suptitle(f"The first mixed episode on test map 0, seed {seed} (colour: failure case)", fontsize=10)
    fig.tight_layout()
    # logged beside the runs they come from: MMEN's (else the first network's) mixed run of that seed
    run = idx.runs[(f"{'mmen' if 'mmen' in logs else networks[0]}@mixed", seed)]
    paths = [save_figure(fig, fig_dir / "drive_trajectories.png", run)]
    if "mmen" in logs:
        fig, (a, b) = plt.subplots(2, 1, figsize=(8, 4), sharex=True)
        plot_gate(a, b, episode(logs["mmen"], 0), f"MMEN's main gate against the failure schedule (seed {seed})")
        fig.tight_layout()
        paths.append(save_figure(fig, fig_dir / "drive_mmen_gate.png", run))
    return paths


