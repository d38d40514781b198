"""Tables I-III, built only from MLflow queries (docs/design.md sections 6-7).

A cell takes the FINISHED ``train`` runs of the same profile and dataset fingerprint, the
latest per (network, seed). A cell with no such run is reported missing, never filled:
the table is still written, marked incomplete, and the command fails.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mmx_bench import tracking
from mmx_bench.io import csv_text, markdown_table, write_all
from mmx_bench.nets import flop_rows
from mmx_bench.sensors import FAILURE_CASES

TABLE2_NETWORKS = ("mmen", "baseline", "netgated", "sensor_dropout")
TABLE2_LABELS = ("Ours", "BL", "NG", "SD")
TABLE2_BEYOND = ("mmen_top2",)  # in table2.csv beside the paper's four, and below its layout in table2.md


class IncompleteTable(RuntimeError):
    """Some cells have no finished run; the message lists them."""


@dataclass
class RunIndex:
    """The latest FINISHED run per (network, seed) of one profile and dataset."""

    runs: dict[tuple[str, int], object] = field(default_factory=dict)
    profile: str = ""  # whose MLflow experiment the runs came from (set by load_runs)
    read: set[str] = field(default_factory=set)  # the networks a table asked for: its provenance names their seeds

    def seeds(self, network: str) -> list[int]:
        self.read.add(network)
        return sorted(s for n, s in self.runs if n == network)

    def values(self, network: str, metric: str) -> list[float]:
        out = []
        for s in self.seeds(network):
            v = self.runs[(network, s)].data.metrics.get(metric)
            if v is not None:
                out.append(float(v))
        return out

    def by_seed(self, network: str, metric: str) -> dict[int, float]:
        """``metric`` of ``network``'s run per seed (seeds whose run lacks it are left out)."""
        return {s: float(self.runs[(network, s)].data.metrics[metric]) for s in self.seeds(network)
                if metric in self.runs[(network, s)].data.metrics}

    def common_seed(self, networks: list[str]) -> int | None:
        """The lowest seed that every one of ``networks`` has a run of (a figure shows one seed)."""
        common = set.intersection(*(set(self.seeds(n)) for n in networks)) if networks else set()
        return min(common) if common else None


def load_runs(profile: str, profile_tag: str, fingerprint: str, seeds: list[int] | None = None,
              uri: str | None = None, kinds: tuple[str, ...] = ("train",),
              keep: Callable[[Any], bool] | None = None) -> RunIndex:
    """The runs of ``kinds`` (``train``: the main matrix; ``ablation``: ablations and checks; ``diagnosis``:
    the evaluation-only stages; ``drive`` and ``robustness``: their runs per network and seed), the newest
    per network and seed among those ``keep`` accepts (``commands.is_current``)."""
    c = tracking.client(uri)
    idx = RunIndex(profile=profile)
    for kind in kinds:  # ablation runs carry their stage as network id, so the kinds never share a key
        flt = (f"tags.`mmx.kind` = '{kind}' AND tags.`mmx.profile` = '{profile_tag}' "
               f"AND tags.`mmx.dataset` = '{fingerprint}'")
        for r in tracking.find_runs(c, tracking.experiment_name(profile), flt):  # newest first
            network = r.data.tags["mmx.network"]
            if "mmx.schedule" in r.data.tags:  # a drive run: one per schedule family
                network = f"{network}@{r.data.tags['mmx.schedule']}"
            key = (network, int(r.data.tags["mmx.seed"]))
            if (seeds is None or key[1] in seeds) and key not in idx.runs and (keep is None or keep(r)):
                idx.runs[key] = r
    return idx


@dataclass(frozen=True)
class Stat:
    mean: float
    std: float
    lo: float
    hi: float
    n: int

    def cell(self, digits: int = 3) -> str:
        if self.n == 0:
            return "missing"
        return f"{self.mean:.{digits}f}" + (f" ± {self.std:.{digits}f}" if self.n > 1 else "")


# Two-sided 95% Student t quantiles for n - 1 degrees of freedom (n = 2 .. 30); the normal beyond.
_T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045]


def stat(values: list[float]) -> Stat:
    n = len(values)
    if n == 0:
        return Stat(math.nan, math.nan, math.nan, math.nan, 0)
    mean = float(np.mean(values))
    if n == 1:
        return Stat(mean, math.nan, math.nan, math.nan, 1)
    std = float(np.std(values, ddof=1))
    half = (_T975[n - 2] if n - 2 < len(_T975) else 1.96) * std / math.sqrt(n)
    return Stat(mean, std, mean - half, mean + half, n)


def finish(what: str, paths: list[Path], missing: list[str], kind: str = "") -> list[Path]:
    """Every report's last step, after it wrote ``paths``: return them, or raise :class:`IncompleteTable` naming
    the runs it lacked (``kind``: "drive ", "robustness ") and where the table, with those cells marked missing,
    was written."""
    if missing:
        raise IncompleteTable(f"{what}: {len(missing)} without a finished {kind}run: {'; '.join(missing)} (written, "
                              f"with what is missing marked, to {', '.join(map(str, paths))})")
    return paths


def banner(missing: list[str], kind: str = "") -> str:
    """The line under a report's provenance naming the runs it lacks."""
    return f"\n**Incomplete:** no finished {kind}run for {', '.join(missing)}.\n" if missing else ""


def provenance(idx: RunIndex, profile_tag: str, fingerprint: str) -> str:
    """The line under each table's title: which profile, dataset and commits its runs came from."""
    commits = sorted({tracking.run_commit(r) for r in idx.runs.values()})
    return (f"Profile `{profile_tag}`, dataset `{fingerprint}`, from MLflow runs of commit(s) {', '.join(commits)}; "
            f"{_seeds_line(idx)}; regenerate with the make target named in the title.\n")


def _seeds_line(idx: RunIndex) -> str:
    """The seeds the runs cover, naming each network that has fewer, so a mean over fewer seeds is never
    read as one over all of them."""
    by_net: dict[str, set[int]] = {}
    for net, seed in idx.runs:
        if net in idx.read or not idx.read:  # a table that read the runs directly: all of them
            by_net.setdefault(net, set()).add(seed)
    every = sorted(set().union(*by_net.values())) if by_net else []
    fewer = [f"{net} {', '.join(map(str, sorted(s)))}" for net, s in sorted(by_net.items()) if len(s) < len(every)]
    return f"seeds {', '.join(map(str, every)) or 'none'}" + (f" (fewer for: {'; '.join(fewer)})" if fewer else "")


# --- Table I -----------------------------------------------------------------------------
def table1(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    rows, md_rows, missing = [], [], []
    for c in FAILURE_CASES:
        s = stat(idx.values("main_gate", f"gate_acc_case{c}"))
        if s.n == 0:
            missing.append(f"main_gate/case{c}")
        rows.append([c, s.mean, s.std, s.n])
        md_rows.append((f"({c})", s.cell(2)))
    paths = [out / "table1.csv", out / "table1.md"]
    csv_doc = csv_text(["case", "gate_acc_mean", "gate_acc_std", "n_seeds"], rows)
    md = ("# Table I: accuracy of the Main Gating Network (`make table1`)\n\n"
          + provenance(idx, profile_tag, fingerprint) + banner(missing) + "\n"
          + markdown_table(("Case", "Accuracy (%)"), md_rows, "cr"))
    write_all(dict(zip(paths, (csv_doc, md), strict=True)))  # all or none
    return finish("table1", paths, missing)


# --- Table II ----------------------------------------------------------------------------
def table2(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    keys = [*(str(c) for c in FAILURE_CASES), "avg"]
    metric = {**{str(c): f"test_mse_case{c}" for c in FAILURE_CASES}, "avg": "test_mse_avg"}
    rows, missing, cells = [], [], {}
    for k in keys:
        for net in (*TABLE2_NETWORKS, *TABLE2_BEYOND):
            s = stat(idx.values(net, metric[k]))
            cells[(k, net)] = s
            if s.n == 0 and net in TABLE2_NETWORKS:  # the paper's table; an extension's gap shows as "missing"
                missing.append(f"{net}/case{k}")
            rows.append([k, net, s.mean, s.std, s.lo, s.hi, s.n])
    paths = [out / "table2.csv", out / "table2.md", out / "table2.tex"]
    csv_doc = csv_text(["case", "network", "mse_mean", "mse_std", "ci95_low", "ci95_high", "n_seeds"], rows)
    label = {k: f"({k})" if k != "avg" else "Avg." for k in keys}
    md_rows = [(label[k], " / ".join(cells[(k, n)].cell() for n in TABLE2_NETWORKS)) for k in keys]
    n_seeds = max((s.n for s in cells.values()), default=0)
    md = ("# Table II: test MSE with different inputs disabled (`make table2`)\n\n"
          + provenance(idx, profile_tag, fingerprint) + banner(missing)
          + (f"\nMean ± sample std over {n_seeds} seeds; 95% intervals in table2.csv.\n" if n_seeds > 1 else "")
          + "\n" + markdown_table(("Case", "Test MSE (" + "/".join(TABLE2_LABELS) + ")"), md_rows, "cc"))
    md += ("\n## Beyond the paper: MMEN with its two largest gate choices (`mmen_top2`)\n\n"
           "Both chosen experts run, mixed by the two renormalised gate weights; trained as stage 3 is.\n\n"
           + markdown_table(("Case", "Ours", "Ours top-2"),
                            [(label[k], cells[(k, "mmen")].cell(), cells[(k, "mmen_top2")].cell()) for k in keys],
                            "crr"))
    md += paired_comparison(idx, metric)
    tex_rows = " \\\\ \\hline\n".join(f"{label[k]} & " + "/ ".join(cells[(k, n)].cell() for n in TABLE2_NETWORKS)
                                      for k in keys)
    tex = ("\\begin{tabular}{|c|c|}\n\\hline\nCase & Test MSE loss (" + "/".join(TABLE2_LABELS) + ") \\\\\n"
           "\\hline\\hline\n" + tex_rows.replace("±", "$\\pm$") + " \\\\ \\hline\n\\end{tabular}\n")
    write_all(dict(zip(paths, (csv_doc, md, tex), strict=True)))  # all or none
    return finish("table2", paths, missing)


def paired_comparison(idx: RunIndex, metric: dict[str, str]) -> str:
    """MMEN minus each other network, paired by seed: mean difference and its 95% interval."""
    from mmx_bench.report.verdicts import paired  # verdicts builds on this module

    if len(idx.seeds("mmen")) < 2:
        return ""
    rows = []
    for net, lab in zip(TABLE2_NETWORKS[1:], TABLE2_LABELS[1:], strict=True):
        for k, m in metric.items():
            st = paired(idx.by_seed("mmen", m), idx.by_seed(net, m)).diff
            if st.n >= 2:
                rows.append((f"Ours - {lab}", k, f"{st.mean:+.4f}", f"[{st.lo:+.4f}, {st.hi:+.4f}]", st.n))
    return ("\n## Paired comparison across seeds\n\nDifference of test MSE, MMEN minus the other network, "
            "paired by seed (negative: MMEN better); an interval that excludes 0 is a difference the seeds support.\n\n"
            + markdown_table(("pair", "case", "mean diff.", "95% interval", "seeds"), rows, "lcrrr"))


# --- Table III ---------------------------------------------------------------------------
def table3(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    rows, md_rows, missing = [], [], []
    for row, spec in flop_rows():
        metric = "test_mse_avg" if spec.multimodal else "test_mse_case0"
        s = stat(idx.values(spec.id, metric))
        flops = idx.values(spec.id, f"flops_paper_{row.key}" if row.key else "flops_paper")
        mflops = flops[0] / 1e6 if flops else math.nan
        if s.n == 0 or math.isnan(mflops):
            missing.append(row.id)
        rows.append([row.id, s.mean, s.std, mflops, math.nan if row.paper_mflops is None else row.paper_mflops])
        md_rows.append((row.paper_row, row.id, s.cell(), "missing" if math.isnan(mflops) else f"{mflops:.2f}M",
                        "-" if row.paper_mflops is None else f"{row.paper_mflops:.2f}M"))
    paths = [out / "table3.csv", out / "table3.md"]
    csv_doc = csv_text(["network", "mse_mean", "mse_std", "mflops", "paper_mflops"], rows)
    md = ("# Table III: test MSE and FLOPs (`make table3`)\n\n"
          + provenance(idx, profile_tag, fingerprint) + banner(missing)
          + "\nReferences and LiDAR with gating: clean inputs (case 0); multi-modal networks: the mean "
            "over cases 1-5. FLOPs in the paper's convention (2 x MACs), batch 1.\n\n"
          + markdown_table(("Network", "id", "Test MSE", "FLOPs", "paper FLOPs"), md_rows, "llrrr"))
    write_all(dict(zip(paths, (csv_doc, md), strict=True)))  # all or none
    return finish("table3", paths, missing)


# --- wall time per stage ---------------------------------------------------------------------
def walltime(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    """Each finished stage's recorded ``wall_time_s`` (training, evaluation, logging), per seed."""
    rows = []
    for (net, seed), run in sorted(idx.runs.items()):
        t = run.data.metrics.get("wall_time_s")
        if t is not None:
            rows.append([run.data.tags.get("mmx.kind", "?"), run.data.tags.get("mmx.stage", "?"), net, seed, float(t)])
    if not rows:
        raise IncompleteTable("no finished stage runs with a wall_time_s metric")
    rows.sort(key=lambda r: -r[4])
    total = {k: sum(r[4] for r in rows if r[0] == k) for k in dict.fromkeys(r[0] for r in rows)}
    md_rows = [(net, stage, kind, seed, f"{t / 60:.1f}", f"{100 * t / total[kind]:.0f}%")
               for kind, stage, net, seed, t in rows]
    paths = [out / "walltime.csv", out / "walltime.md"]
    csv_doc = csv_text(["kind", "stage", "network", "seed", "wall_time_s"], rows)
    totals = ", ".join(f"{k} {v / 60:.1f} min" for k, v in total.items())
    md = ("# Wall time per stage (`make walltime`)\n\n"
          + provenance(idx, profile_tag, fingerprint)
          + "\nAs recorded by each stage run (`wall_time_s`: training, evaluation, FLOP counting and "
            f"logging; not the dataset). Totals: {totals} of stage time; `make -j2` runs two stages at "
            "a time.\n\n"
          + markdown_table(("network", "stage", "kind", "seed", "minutes", "share of its kind"), md_rows,
                           "lllrrr"))
    write_all(dict(zip(paths, (csv_doc, md), strict=True)))  # all or none
    return paths


TABLES = {"table1": table1, "table2": table2, "table3": table3, "walltime": walltime}
