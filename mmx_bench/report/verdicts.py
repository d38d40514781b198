"""How a claim is judged from per-seed numbers: the rule of every claim and ablation verdict.

A comparison of two networks (or a network and its ablation) is paired by seed. With two or
more seeds a directional claim *holds* when the 95% interval of the paired difference
excludes 0 on the claimed side, is *contradicted* when it excludes 0 on the other side, and
is *not resolved* otherwise. An equivalence claim holds when the whole interval lies inside
the margin, and is contradicted when the whole interval lies outside it. With one seed
there is no interval: the verdict is ``not resolved`` and only the direction is reported.
Thresholds of another kind are judged where they are defined: the fitness bands
(``report.fitness``), the precision check's seed noise (``report.precision``) and the
benchmark's targets (``bench.report``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mmx_bench.io import fmt
from mmx_bench.report.tables import Stat, stat

HOLDS, CONTRADICTED, NOT_RESOLVED = "holds", "contradicted", "not resolved"


@dataclass(frozen=True)
class Paired:
    a: Stat  # the first side's values over the common seeds
    b: Stat
    diff: Stat  # a - b, per seed

    @property
    def seeds(self) -> int:
        return self.diff.n


def paired(a: dict[int, float], b: dict[int, float]) -> Paired:
    """Per-seed values of two sides, compared on the seeds both have."""
    seeds = sorted(set(a) & set(b))
    return Paired(stat([a[s] for s in seeds]), stat([b[s] for s in seeds]), stat([a[s] - b[s] for s in seeds]))


def directional(p: Paired, claimed_sign: int) -> str:
    """``a - b`` has the claimed sign (+1: a larger)."""
    d = p.diff
    if d.n < 2 or math.isnan(d.lo):
        return NOT_RESOLVED
    if d.lo > 0 or d.hi < 0:
        return HOLDS if math.copysign(1, d.mean) == claimed_sign else CONTRADICTED
    return NOT_RESOLVED


def equivalent(p: Paired, margin: float) -> str:
    """``|a - b| <= margin`` (the whole interval inside +-margin), or clearly not."""
    d = p.diff
    if d.n < 2 or math.isnan(d.lo):
        return NOT_RESOLVED
    if -margin <= d.lo and d.hi <= margin:
        return HOLDS
    if d.lo > margin or d.hi < -margin:
        return CONTRADICTED
    return NOT_RESOLVED


def at_least(s: Stat, threshold: float) -> str:
    """A mean over seeds is at least ``threshold``: its interval at or above it, or below it."""
    if s.n < 2 or math.isnan(s.lo):
        return NOT_RESOLVED
    if s.lo >= threshold:
        return HOLDS
    if s.hi < threshold:
        return CONTRADICTED
    return NOT_RESOLVED


def above(s: Stat, threshold: float) -> str:
    """A mean over seeds is above ``threshold``: its interval wholly above it, or nowhere above it."""
    if s.n < 2 or math.isnan(s.lo):
        return NOT_RESOLVED
    if s.lo > threshold:
        return HOLDS
    if s.hi <= threshold:
        return CONTRADICTED
    return NOT_RESOLVED


@dataclass(frozen=True)
class Claim:
    """One claim, judged: the paper's number or statement, ours (the mean paired difference, or the share or
    ratio named), its 95% interval, the verdict and the numbers behind it in words."""

    id: str
    text: str
    paper: str
    measured: float
    low: float
    high: float
    verdict: str
    detail: str


def pair_claim(cid: str, text: str, paper: str, a: dict[int, float], b: dict[int, float], sign: int,
               what: str) -> Claim:
    """``a`` against ``b`` paired by seed, claimed to differ with ``sign`` (+1: ``a`` larger). With one seed the
    detail says whether the direction agrees, which is all one seed can say."""
    p = paired(a, b)
    if p.seeds == 0:  # never ran, which is not the same as undecided
        return Claim(cid, text, paper, math.nan, math.nan, math.nan, NOT_RESOLVED, f"{what}: n/a (missing runs)")
    detail = (f"{what}: {p.a.cell(4)} vs {p.b.cell(4)}, paired difference {fmt(p.diff.mean, '+.4f', 'n/a')} over "
              f"{p.seeds} seed(s)")
    if p.seeds == 1:
        agrees = p.diff.mean * sign > 0  # False for a NaN (a diverged run) and for no difference
        detail += f"; the direction {'agrees' if agrees else 'does not agree'} with the claim (no interval)"
    return Claim(cid, text, paper, p.diff.mean, p.diff.lo, p.diff.hi, directional(p, sign), detail)


def claims_markdown(claims: list[Claim]) -> str:
    """One line per claim: what it says, the numbers it rests on, its interval and verdict."""
    def interval(c: Claim) -> str:
        return "" if math.isnan(c.low) else f", 95% interval [{c.low:+.4f}, {c.high:+.4f}]"

    return "".join(f"- {c.text}: {c.detail}{interval(c)}: **{c.verdict}**\n" for c in claims)


def all_of(parts: list[str]) -> str:
    """A claim made of several: holds if every part holds, contradicted if any part is."""
    if CONTRADICTED in parts:
        return CONTRADICTED
    return HOLDS if parts and all(v == HOLDS for v in parts) else NOT_RESOLVED
