"""What ``make bench`` times and how: a :class:`Timing` per (row, batch, variant), measured in interleaved
rounds (a burst of load hits every timing alike), reported as the median of the rounds' medians."""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch.utils import benchmark


@dataclass
class Timing:
    """One thing to time: a Table III row (or an MMEN part) at one batch size under one variant."""

    network: str  # Table III row id (mmen_lidar, mmen_camera) or mmen for the mixed batch
    route: str  # lidar | camera | mixed for MMEN, - otherwise
    batch: int
    variant: str
    stage: str
    fn: Callable[[], object]
    mflops: float  # per sample, paper convention, eager model
    times: list[float] = field(default_factory=list)  # per round: the median seconds per call


@dataclass(frozen=True)
class Rounds:
    """How long the benchmark measures: ``rounds`` interleaved rounds, each timing a blocked autorange of at
    least ``min_run_time`` s after ``warmup`` calls; ``quick`` (``--quick``, the tests) also shortens the
    training half."""

    rounds: int = 5
    min_run_time: float = 0.5
    warmup: int = 10
    quick: bool = False


FULL, QUICK = Rounds(), Rounds(rounds=1, min_run_time=0.01, warmup=1, quick=True)


def measure(timings: list[Timing], threads: int, how: Rounds, log: Callable[[str], None] = print) -> None:
    """Warm every timing up, then time them all once per round (interleaved), in inference mode."""
    torch.set_num_threads(threads)
    rounds, min_run_time = how.rounds, how.min_run_time
    with torch.inference_mode():
        for c in timings:
            for _ in range(how.warmup if c.batch == 1 else max(1, how.warmup // 5)):
                c.fn()
        for r in range(rounds):
            # Rotate the order each round so no timing always follows the same neighbour.
            order = timings[r % len(timings):] + timings[: r % len(timings)]
            for c in order:
                t = benchmark.Timer("fn()", globals={"fn": c.fn}, num_threads=threads)
                c.times.append(t.blocked_autorange(min_run_time=min_run_time).median)
            log(f"bench: round {r + 1}/{rounds} done")


def result_rows(timings: list[Timing], baseline_mflops: float, threads: int) -> list[dict[str, object]]:
    base = {(c.batch, c.variant): statistics.median(c.times) for c in timings if c.network == "baseline"}
    rows = []
    for c in timings:
        med = statistics.median(c.times)
        q = statistics.quantiles(c.times, n=4) if len(c.times) > 1 else [med, med, med]
        speedup = base[(c.batch, c.variant)] / med if (c.batch, c.variant) in base else float("nan")
        flop_ratio = baseline_mflops / c.mflops
        rows.append({
            "network": c.network, "route": c.route, "batch": c.batch, "median_ms": round(1e3 * med, 4),
            "throughput_sps": round(c.batch / med, 2), "speedup_vs_baseline": round(speedup, 4),
            "flop_ratio_vs_baseline": round(flop_ratio, 4), "variant": c.variant,
            "pct_of_flop_ratio": round(100 * speedup / flop_ratio, 1), "iqr_ms": round(1e3 * (q[2] - q[0]), 4),
            "rounds": len(c.times), "threads": threads, "mflops": c.mflops,
        })
    return rows
