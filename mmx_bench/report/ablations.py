"""Section IV-D's ablations (Fig. 8) from MLflow: ``ablations.{csv,md}`` and ``figures/fig8_*.png``.

Each ablated stage is compared with the regular stage on the same data and seeds:

- step 1.1 with both gate losses (``s11``), without the sparsity loss (``s11_nosparsity``),
  without the negative-entropy loss (``s11_noentropy``) and without either (``s11_noreg``);
- step 2.1 with and without the sparsity loss (``s21_caseN`` / ``s21_noreg_caseN``);
- steps 1.1 and 2.1 fusing as equation 4's mixture (the regular stages) or concatenating the
  gated features (``s11_concat``, ``s21_concat_caseN``, the earlier reading);
- MMEN trained in steps (``mmen``, its main gate from ``s22``) and end to end (``mmen_e2e``).

Gate statistics come from the per-sample gate outputs every run logged
(``predictions_test.csv``), through the evaluation's own :func:`mmx_bench.evaluate.gate_stats`,
so runs made before those metrics existed are read the same way as new ones.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from mmx_bench import evaluate
from mmx_bench.io import markdown_table, write_all
from mmx_bench.report.figures import N_FRAMES, SENSOR_COLORS, predictions, save_figure
from mmx_bench.report.tables import IncompleteTable, RunIndex, Stat, banner, csv_text, finish, provenance, stat
from mmx_bench.report.verdicts import Claim, claims_markdown, pair_claim
from mmx_bench.sensors import FAILURE_CASES, SENSOR_NAMES, WINDOW_NAMES

S11_VARIANTS = {"s11": "both losses", "s11_nosparsity": "no sparsity loss", "s11_noentropy": "no neg.-entropy loss",
                "s11_noreg": "neither loss", "s11_concat": "both losses; features concatenated, not summed"}
S21_PAIRS = [(f"s21_case{c}", f"s21_noreg_case{c}") for c in FAILURE_CASES]
S21_CONCAT = [f"s21_concat_case{c}" for c in FAILURE_CASES]  # the gated features concatenated, not summed
MMEN_VARIANTS = {"mmen": "multi-step (s11 .. s3)", "mmen_e2e": "end to end"}
USED = 0.05  # an expert counts as used when it holds the largest gate value on >= 5% of the test frames
WINDOW_COLORS = ("tab:blue", "tab:cyan", "tab:green", "tab:orange", "tab:red")


def needed() -> list[str]:
    """Every network id the ablation table and figures read (``main_gate`` scores the regular MMEN)."""
    return [*S11_VARIANTS, *(n for pair in S21_PAIRS for n in pair), *S21_CONCAT, *MMEN_VARIANTS, "main_gate"]


def columns_2d(df: pd.DataFrame, key: str) -> np.ndarray | None:
    """The ``key_0, key_1, ...`` columns of a predictions table as one ``[N, k]`` array."""
    cols = [c for c in df.columns if c.startswith(f"{key}_") and c[len(key) + 1:].isdigit()]
    return df[sorted(cols, key=lambda c: int(c[len(key) + 1:]))].to_numpy(np.float64) if cols else None


def gate_values(df: pd.DataFrame) -> np.ndarray:
    """Per-frame gate values: a soft gate's outputs, else the softmax of the gate logits."""
    arrays = {k: a for k in ("gate", "gate_logits") if (a := columns_2d(df, k)) is not None}
    g = evaluate.gate_probabilities(arrays)
    if g is None:
        raise IncompleteTable("a run's predictions_test.csv has no gate_* or gate_logits_* columns")
    return g


def case_frames(df: pd.DataFrame, case: int) -> pd.DataFrame:
    return df[df["case"] == case].sort_values("index")


@dataclass
class Cell:
    """One (network, case) of the table: each metric's value per seed."""

    per_seed: dict[str, dict[int, float]]

    def get(self, metric: str) -> Stat:
        return stat(list(self.per_seed.get(metric, {}).values()))


def cell(idx: RunIndex, network: str, case: int) -> Cell:
    """Gate statistics of ``network`` on test ``case`` and its test MSE, per seed."""
    per_seed: dict[str, dict[int, float]] = {}
    for seed in idx.seeds(network):
        run = idx.runs[(network, seed)]
        df = case_frames(predictions(run), case)
        if df.empty:
            continue
        values = evaluate.gate_stats(gate_values(df))
        values["experts_used"] = float(sum(v >= USED for k, v in values.items() if k.startswith("usage_")))
        if f"test_mse_case{case}" in run.data.metrics:
            values["test_mse"] = float(run.data.metrics[f"test_mse_case{case}"])
        for k, v in values.items():
            per_seed.setdefault(k, {})[seed] = v
    return Cell(per_seed)




def ablation_tables(idx: RunIndex, out: Path, profile_tag: str, fingerprint: str) -> list[Path]:
    """Write ``ablations.{csv,md}``: the step-1.1, step-2.1 and MMEN sections, then the claims they test."""
    missing = [n for n in needed() if not idx.seeds(n)]
    rows: list[list[object]] = []  # ablations.csv, filled by each section in the order of ablations.md
    s11_md, s11 = _s11_section(idx, rows)
    s21_md, s21 = _s21_section(idx, rows)
    md = ["# Ablations of section IV-D (`make table-ablations`)\n\n", provenance(idx, profile_tag, fingerprint),
          banner(missing), s11_md, s21_md, _mmen_section(idx, rows)]
    md.append("\n## The paper's claims, checked on these runs\n\n"
              + claims_markdown(ablation_claims(idx, s11, s21, readings=True))
              + "\nWith several seeds a claim holds when the 95% interval of its paired difference excludes 0 on the "
                "claimed side; with one seed only the direction is reported (`SEEDS=\"0 1 2\"` for intervals).\n")
    paths = [out / "ablations.csv", out / "ablations.md"]
    write_all({paths[0]: csv_text(["part", "stage", "case", "metric", "mean", "std", "n_seeds"], rows),
               paths[1]: "".join(md)})  # all or none
    return finish("table-ablations", paths, missing)


def _record(rows: list[list[object]], part: str, network: str, case: int, c: Cell) -> None:
    """Append one ablations.csv row per metric of ``c``, by metric name."""
    for metric in sorted(c.per_seed):
        s = c.get(metric)
        rows.append([part, network, case, metric, s.mean, s.std, s.n])


def _s11_section(idx: RunIndex, rows: list[list[object]]) -> tuple[str, dict[str, Cell]]:
    """Step 1.1 with and without its gate losses on clean inputs: the Markdown section and its cells."""
    md_rows, cells = [], s11_cells(idx)
    for n, label in S11_VARIANTS.items():
        c = cells[n]
        _record(rows, "s11", n, 0, c)
        md_rows.append((n, label, _param(idx, n, "cfg.alpha"), _param(idx, n, "cfg.beta"), c.get("test_mse").cell(),
                        c.get("gate_max").cell(), c.get("gate_entropy").cell(),
                        *(_pct(c.get(f"usage_{w}")) for w in WINDOW_NAMES), c.get("experts_used").cell(1)))
    return ("\n## Step 1.1: the LiDAR window gate with and without its losses (clean test inputs)\n\n"
            "Mean max gate: 1 = one-hot, 0.2 = uniform. Entropy in nats (0 .. 1.61). Usage: share of test "
            f"frames on which that window has the largest gate value; used = windows with >= {USED:.0%}.\n\n"
            + markdown_table(("stage", "losses", "alpha", "beta", "test MSE", "mean max gate", "entropy",
                              *WINDOW_NAMES, "used"), md_rows, "llrrrrr" + "r" * len(WINDOW_NAMES) + "r")), cells


def _s21_section(idx: RunIndex, rows: list[list[object]]) -> tuple[str, dict[str, Cell]]:
    """Each case's step-2.1 network with and without the sparsity loss, and concatenating: section and cells."""
    md_rows, cells = [], s21_cells(idx)
    for c_id, (reg, noreg), concat in zip(FAILURE_CASES, S21_PAIRS, S21_CONCAT, strict=True):
        for n in (reg, noreg, concat):
            c = cells[n]
            _record(rows, "s21", n, c_id, c)
            md_rows.append((f"({c_id})", n, c.get("test_mse").cell(), c.get("gate_max").cell(),
                            c.get("gate_entropy").cell(),
                            *(_pct(c.get(f"usage_{s}")) for s in SENSOR_NAMES)))
    return ("\n## Step 2.1: the sensor gate with and without the sparsity loss (Fig. 8b), and concatenating "
            "instead of summing, each on its own case\n\n"
            "Mean max gate: 1 = one-hot, 0.25 = uniform; entropy 0 .. 1.39 nats.\n\n"
            + markdown_table(("case", "stage", "test MSE", "mean max gate", "entropy", *SENSOR_NAMES), md_rows,
                             "llrrrrrrr")), cells


def _mmen_section(idx: RunIndex, rows: list[list[object]]) -> str:
    """MMEN trained in steps against end to end, per case and on average: the Markdown section."""
    md_rows = []
    for c_id in FAILURE_CASES:
        for n, label in MMEN_VARIANTS.items():
            acc_src = "main_gate" if n == "mmen" else n  # the regular MMEN's main gate is s22's, scored there
            c = cell(idx, n, c_id)
            c.per_seed["gate_acc"] = {s: idx.runs[(acc_src, s)].data.metrics[f"gate_acc_case{c_id}"]
                                      for s in idx.seeds(acc_src)}
            _record(rows, "mmen", n, c_id, c)
            md_rows.append((f"({c_id})", n, label, c.get("test_mse").cell(), c.get("gate_acc").cell(1),
                            c.get("gate_max").cell(), *(_pct(c.get(f"usage_{s}")) for s in SENSOR_NAMES)))
    for n, label in MMEN_VARIANTS.items():  # the runs' own average over the cases; no gate columns
        s = stat(idx.values(n, "test_mse_avg"))
        rows.append(["mmen", n, "avg", "test_mse", s.mean, s.std, s.n])
        md_rows.append(("Avg.", n, label, s.cell(), "", "", "", "", "", ""))
    return ("\n## MMEN trained in steps or end to end (Fig. 8a)\n\n"
            "Gate accuracy as in Table I: share of test frames on which the main gate picks the sensor that "
            "case's step-2.1 network weights most. Routed: share of frames sent to each sensor's expert.\n\n"
            + markdown_table(("case", "stage", "training", "test MSE", "gate acc. (%)", "mean max gate",
                              *(f"routed {s}" for s in SENSOR_NAMES)), md_rows, "lllrrrrrrr"))


def _param(idx: RunIndex, network: str, name: str) -> str:
    seeds = idx.seeds(network)
    return idx.runs[(network, seeds[0])].data.params.get(name, "?") if seeds else "missing"


def _pct(s: Stat) -> str:
    return "missing" if s.n == 0 else f"{100 * s.mean:.0f}%"


def s11_cells(idx: RunIndex, readings: bool = True) -> dict[str, Cell]:
    """The step-1.1 variants on clean inputs (case 0): every one, or (``readings=False``) those the paper's
    claims read (each cell reads its runs' predictions)."""
    names = S11_VARIANTS if readings else ("s11", "s11_nosparsity", "s11_noentropy")
    return {n: cell(idx, n, 0) for n in names}


def s21_cells(idx: RunIndex, readings: bool = True) -> dict[str, Cell]:
    """Each step-2.1 network, regular, without the sparsity loss and (``readings``) concatenating, on its own
    case."""
    return {n: cell(idx, n, c) for c, (reg, noreg), concat in zip(FAILURE_CASES, S21_PAIRS, S21_CONCAT, strict=True)
            for n in ((reg, noreg, concat) if readings else (reg, noreg))}


def ablation_claims(idx: RunIndex, s11: dict[str, Cell], s21: dict[str, Cell], readings: bool = False) -> list[Claim]:
    """Section IV-D's claims, each comparing a regular stage with its ablation seed by seed (``make claims``
    judges them with the others); with ``readings`` also the two comparisons of this suite's reading of the
    stage networks (a sum of the gated features against their concatenation), which the paper does not make."""
    def metric(name: str, m: str, cells: dict[str, Cell]) -> dict[int, float]:
        return cells[name].per_seed.get(m, {}) if name in cells else {}

    def s21_mean(stages: list[str]) -> dict[int, float]:
        """Per seed, the mean max gate over the five cases' networks (seeds that have all five)."""
        per = [metric(n, "gate_max", s21) for n in stages]
        seeds = set.intersection(*(set(p) for p in per))
        return {s: float(np.mean([p[s] for p in per])) for s in seeds}

    regular, without = [r for r, _ in S21_PAIRS], [n for _, n in S21_PAIRS]
    out = [pair_claim("mmen_e2e_worse", "End-to-end training of MMEN works worse than the multi-step training "
                      "(Fig. 8a)", "worse (no number)", idx.by_seed("mmen_e2e", "test_mse_avg"),
                      idx.by_seed("mmen", "test_mse_avg"), +1, "test MSE avg, end to end vs multi-step"),
           pair_claim("sparsity_confident_s11", "The sparsity loss makes the step-1.1 gate more confident",
                      "more confident (Fig. 5)", metric("s11", "gate_max", s11),
                      metric("s11_nosparsity", "gate_max", s11), +1, "mean max gate, with vs without it"),
           pair_claim("sparsity_confident_s21", "The sparsity loss makes the step-2.1 gates more confident",
                      "more confident (Fig. 8b)", s21_mean(regular), s21_mean(without), +1,
                      "mean max gate over cases 1-5, with vs without it"),
           pair_claim("nentropy_prevents_collapse", "The negative-entropy loss keeps the step-1.1 selection from "
                      "collapsing onto fewer windows", "3 windows without it: left / center / rightmost",
                      metric("s11", "experts_used", s11), metric("s11_noentropy", "experts_used", s11), +1,
                      f"windows used (>= 5% of frames), with vs without it (the leftmost chosen on "
                      f"{_pct(s11['s11_noentropy'].get('usage_leftmost')) if 's11_noentropy' in s11 else 'missing'}"
                      " of frames without it)")]
    if readings:
        out += [pair_claim("mixture_confident_s11", "(Not the paper's claim: its reading.) Fusing as equation 4's "
                           "mixture makes the step-1.1 gate more confident than concatenating", "-",
                           metric("s11", "gate_max", s11), metric("s11_concat", "gate_max", s11), +1,
                           "mean max gate, summed vs concatenated"),
                pair_claim("mixture_confident_s21", "(Not the paper's claim: its reading.) The same for the "
                           "step-2.1 gates", "-", s21_mean(regular), s21_mean(S21_CONCAT), +1,
                           "mean max gate over cases 1-5, summed vs concatenated")]
    return out


# --- Fig. 8 --------------------------------------------------------------------------------
def _gate_plot(ax, df: pd.DataFrame, names: tuple[str, ...], colors) -> None:
    g = gate_values(df)
    x = df["index"].to_numpy()
    for j, name in enumerate(names):
        ax.plot(x, g[:, j], lw=0.9, color=colors[j], label=name)
    ax.set_ylim(-0.02, 1.02)


def _per_case_panels(run: Callable[[str], object], columns: list[tuple[str, Callable[[int], str]]], path: Path,
                     log_to: object) -> Path:
    """One row per failure case, one column per (title, the stage shown for case c): sensor gate values."""
    colors = [SENSOR_COLORS[s] for s in SENSOR_NAMES]
    fig, axes = plt.subplots(len(FAILURE_CASES), len(columns), figsize=(4.5 * len(columns), 10), sharex=True,
                             sharey=True)
    for row, c in zip(axes, FAILURE_CASES, strict=True):
        for ax, (_, stage_of) in zip(row, columns, strict=True):
            _gate_plot(ax, case_frames(predictions(run(stage_of(c))), c).head(N_FRAMES), SENSOR_NAMES, colors)
        row[0].set_ylabel(f"case ({c})")
    for ax, (title, _) in zip(axes[0], columns, strict=True):
        ax.set_title(title)
    axes[0][-1].legend(ncol=4, fontsize=8, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("test frame")
    return save_figure(fig, path, log_to)


def fig8(idx: RunIndex, out: Path) -> list[Path]:
    seed = idx.common_seed([n for n in needed() if n != "main_gate"])
    if seed is None:
        raise IncompleteTable("the Fig. 8 panels need one seed with runs of every ablation and its regular stage")
    out = out / "figures"
    run = lambda n: idx.runs[(n, seed)]  # noqa: E731
    paths = []

    # Step 1.1's window gate, regular and ablated (the paper's Fig. 5b).
    fig, axes = plt.subplots(len(S11_VARIANTS), 1, figsize=(10, 8), sharex=True)
    for ax, (n, label) in zip(axes, S11_VARIANTS.items(), strict=True):
        _gate_plot(ax, case_frames(predictions(run(n)), 0).head(N_FRAMES), WINDOW_NAMES, WINDOW_COLORS)
        ax.set_ylabel(f"{n}\n({label})", fontsize=8)
    axes[0].legend(ncol=5, fontsize=8, loc="upper right")
    axes[0].set_title(f"Fig. 8 (step 1.1): LiDAR window gate over test frames, seed {seed}")
    axes[-1].set_xlabel("test frame")
    paths.append(save_figure(fig, out / "fig8_s11_gates.png", run("s11_noreg")))

    # Step 2.1's sensor gate with and without the sparsity loss (Fig. 8b).
    paths.append(_per_case_panels(run, [("step 2.1 with the sparsity loss (s21)", lambda c: f"s21_case{c}"),
                                        ("without it (s21_noreg): Fig. 8(b)", lambda c: f"s21_noreg_case{c}"),
                                        ("concatenated, not summed (s21_concat)", lambda c: f"s21_concat_case{c}")],
                                  out / "fig8_s21_gates.png", run("s21_noreg_case5")))
    # The main gate of MMEN trained in steps against end to end (Fig. 8a).
    paths.append(_per_case_panels(run, [("main gate, multi-step training (s22, used by mmen)", lambda c: "mmen"),
                                        ("main gate trained end to end (mmen_e2e): Fig. 8(a)", lambda c: "mmen_e2e")],
                                  out / "fig8_e2e_main_gate.png", run("mmen_e2e")))
    return paths
