"""The paper's claims, each with the paper's number, ours over seeds and a verdict (``make claims``).

Everything comes from MLflow runs (the matrix, the ablations); every verdict follows the one
rule of :mod:`mmx_bench.report.verdicts`: paired by seed, a 95% interval, and ``holds``,
``contradicted`` or ``not resolved``. With one seed nothing is resolved.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mmx_bench.io import fmt, markdown_table, write_all
from mmx_bench.nets import network_spec
from mmx_bench.report import verdicts
from mmx_bench.report.ablations import ablation_claims, s11_cells, s21_cells
from mmx_bench.report.tables import RunIndex, csv_text, finish, provenance, stat
from mmx_bench.report.verdicts import Claim, pair_claim

EQUIVALENCE_MARGIN = 0.10  # "MMEN equals BL": within +-10% of BL's mean test MSE
ALWAYS = 0.95  # "always picks LiDAR": at least 95% of the frames
FLOP_TOLERANCE = 0.05  # each route's FLOP ratio within 5% of the paper's


def _paper_flop_ratio() -> dict[str, float]:
    """Table III (the registry's paper numbers): the baseline's FLOPs over each MMEN route's, by route key."""
    base = network_spec("baseline").rows[0].paper_mflops
    return {row.key: base / row.paper_mflops for row in network_spec("mmen").rows}


PAPER_FLOP_RATIO = _paper_flop_ratio()
FLOPS_TEXT = "MMEN needs 3.5-5.7x fewer FLOPs than the baseline"  # section IV-E's words
FLOPS_PAPER = " - ".join(f"{r:.2f}x" for r in sorted(PAPER_FLOP_RATIO.values()))
# Table II, average and case 2 (Ours / BL / NG / SD)
PAPER_AVG = {"mmen": 0.026, "baseline": 0.026, "netgated": 0.022, "sensor_dropout": 0.031}
PAPER_CASE2 = {"mmen": 0.033, "baseline": 0.026, "netgated": 0.023, "sensor_dropout": 0.045}
LABEL = {"mmen": "MMEN", "baseline": "BL", "netgated": "NG", "sensor_dropout": "SD"}


def _all_of(cid: str, text: str, paper: str, parts: list[Claim], sign: int) -> Claim:
    """A claim made of several pairwise ones: holds if all hold, contradicted if any is. Its numbers
    are those of the weakest part: the interval reaching furthest against the claimed ``sign``."""
    v = verdicts.all_of([c.verdict for c in parts])

    def against(c: Claim) -> float:
        edge = c.high if sign < 0 else -c.low
        return edge if not math.isnan(edge) else (c.measured if sign < 0 else -c.measured)

    worst = max(parts, key=lambda c: against(c) if not math.isnan(against(c)) else -math.inf) if parts else None
    return Claim(cid, text, paper, worst.measured if worst else math.nan, worst.low if worst else math.nan,
                 worst.high if worst else math.nan, v, "; ".join(c.detail for c in parts))


def build_claims(idx: RunIndex) -> list[Claim]:
    out = []
    # Table I case 1 / section IV-C: with LiDAR on, the gate picks LiDAR.
    s = stat(list(idx.by_seed("main_gate", "select_case1_lidar").values()))
    out.append(Claim("main_gate_picks_lidar_case1", "The main gate picks LiDAR whenever it is on (case 1)",
                     "always (Table I case 1: 100%)", s.mean, s.lo, s.hi, verdicts.at_least(s, ALWAYS),
                     f"share of case-1 test frames routed to LiDAR {s.cell(3)} (claim: >= {ALWAYS:.0%})"))
    # Table II: MMEN's average equals BL's.
    mm, bl = idx.by_seed("mmen", "test_mse_avg"), idx.by_seed("baseline", "test_mse_avg")
    p = verdicts.paired(mm, bl)
    margin = EQUIVALENCE_MARGIN * p.b.mean if p.seeds else math.nan
    v = verdicts.equivalent(p, margin) if p.seeds else verdicts.NOT_RESOLVED
    # which way it differs, wherever the interval says so (also when equivalence is not resolved)
    way = {verdicts.HOLDS: " (MMEN worse)", verdicts.CONTRADICTED: " (MMEN better)"}.get(
        verdicts.directional(p, +1), "")
    out.append(Claim("mmen_equals_baseline_avg", f"MMEN's average test MSE equals the baseline's (within "
                     f"+-{EQUIVALENCE_MARGIN:.0%})", f"{PAPER_AVG['mmen']} vs {PAPER_AVG['baseline']}",
                     p.diff.mean, p.diff.lo, p.diff.hi, v,
                     f"MMEN {p.a.cell(4)} vs BL {p.b.cell(4)}, paired difference "
                     f"{fmt(p.diff.mean, '+.4f', 'n/a')}, margin +-{margin:.4f}{way}"))
    # Table II: NetGated is best on average.
    others = [n for n in PAPER_AVG if n != "netgated"]
    parts = [pair_claim(f"netgated_best_avg_vs_{n}", "", "", idx.by_seed("netgated", "test_mse_avg"),
                         idx.by_seed(n, "test_mse_avg"), -1, f"NG vs {LABEL[n]}") for n in others]
    out.append(_all_of("netgated_best_avg", "NetGated has the lowest average test MSE",
                       " / ".join(f"{LABEL[n]} {PAPER_AVG[n]}" for n in PAPER_AVG), parts, -1))
    # Table II case 2: Sensor Dropout is worst with the LiDAR off.
    others = [n for n in PAPER_CASE2 if n != "sensor_dropout"]
    parts = [pair_claim(f"sensor_dropout_worst_case2_vs_{n}", "", "",
                         idx.by_seed("sensor_dropout", "test_mse_case2"), idx.by_seed(n, "test_mse_case2"), +1,
                         f"SD vs {LABEL[n]}") for n in others]
    out.append(_all_of("sensor_dropout_worst_case2", "Sensor Dropout has the highest test MSE with the LiDAR off "
                       "(case 2)", " / ".join(f"{LABEL[n]} {PAPER_CASE2[n]}" for n in PAPER_CASE2), parts, +1))
    out.append(_flops_claim(idx))
    # Section IV-D and Fig. 8.
    out += ablation_claims(idx, s11_cells(idx, readings=False), s21_cells(idx, readings=False))
    out += drive_claims(idx)
    return out


def drive_claims(idx: RunIndex) -> list[Claim]:
    """The closed-loop questions of ``make drive`` (the paper does not drive); not resolved without drive runs."""
    from mmx_bench.drive.run import drive_networks
    from mmx_bench.report.drive import most_autonomous, offline_vs_closed_loop

    nets = drive_networks()
    return [most_autonomous(idx, nets), offline_vs_closed_loop(idx, nets)]


def _flops_claim(idx: RunIndex) -> Claim:
    """Baseline FLOPs over MMEN's (fvcore, the paper's convention): per route, and weighted by the routes taken."""
    base = idx.by_seed("baseline", "flops_paper")
    routes = {r: idx.by_seed("mmen", f"flops_paper_{r}") for r in PAPER_FLOP_RATIO}
    mixed = idx.by_seed("mmen", "flops_paper")
    if not base or not all(routes.values()) or not mixed:
        return Claim("mmen_flops_fewer", FLOPS_TEXT, FLOPS_PAPER,
                     math.nan, math.nan, math.nan, verdicts.NOT_RESOLVED, "missing runs")
    b = float(np.mean(list(base.values())))
    ratio = {r: b / float(np.mean(list(v.values()))) for r, v in routes.items()}
    ok = all(abs(ratio[r] / PAPER_FLOP_RATIO[r] - 1) <= FLOP_TOLERANCE for r in ratio)
    weighted = b / float(np.mean(list(mixed.values())))
    return Claim("mmen_flops_fewer", FLOPS_TEXT, FLOPS_PAPER, weighted,
                 ratio["camera"], ratio["lidar"], verdicts.HOLDS if ok else verdicts.CONTRADICTED,
                 f"camera route {ratio['camera']:.2f}x, LiDAR route {ratio['lidar']:.2f}x (it holds when each is"
                 f" within {FLOP_TOLERANCE:.0%} of the paper's), {weighted:.2f}x weighted by the routes MMEN took on"
                 " the test cases 1-5; the interval columns hold the two routes, not a confidence interval")


def claims_table(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    claims = build_claims(idx)
    paths = [out / "claims.csv", out / "claims.md"]
    csv_doc = csv_text(["claim", "paper", "measured", "interval_low", "interval_high", "verdict"],
                       [[c.id, c.paper, c.measured, c.low, c.high, c.verdict] for c in claims])
    n_seeds = max((len(idx.seeds(n)) for n in PAPER_AVG), default=0)
    md = ("# The paper's claims, judged (`make claims`)\n\n" + provenance(idx, profile_tag, fingerprint)
          + f"\n{n_seeds} seed(s). A comparison is paired by seed; *holds* / *contradicted* when the 95% interval "
            "of the paired difference excludes 0 on the claimed / the other side, *not resolved* otherwise "
            "(always with one seed). Equivalence: the whole interval inside "
            f"+-{EQUIVALENCE_MARGIN:.0%} of BL's mean. Measured: the "
            "mean paired difference (first named minus second), or the share / ratio named.\n\n"
          + markdown_table(("claim", "paper", "measured", "95% interval", "verdict"),
                           [(c.text, c.paper, fmt(c.measured, ".4g"), f"[{fmt(c.low, '.4g')}, {fmt(c.high, '.4g')}]",
                             f"**{c.verdict}**") for c in claims], "llrrl")
          + "\n## The numbers behind each verdict\n\n" + "".join(f"- {c.text}: {c.detail}\n" for c in claims))
    write_all(dict(zip(paths, (csv_doc, md), strict=True)))  # all or none
    missing = [n for n in (*PAPER_AVG, "main_gate") if not idx.seeds(n)]
    return finish("claims", paths, missing)


