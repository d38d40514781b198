"""Time synchronisation at 5 Hz by dropping redundant frames (paper section IV-B).

A recording's streams (three cameras, the LiDAR, the steering command) run at their
own rates (e.g. 30, 10 and 50 Hz). We lay a 5 Hz grid of ticks over the recording and,
per tick, take each stream's message nearest in time. If some stream has no message
within ``tolerance_s`` of the tick, the tick is dropped and counted against that
stream. Keeping the tolerance under half the tick period means no message serves two
ticks, so every kept frame is a distinct moment; every other message is "redundant"
and simply not read.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

RATE_HZ = 5.0  # the paper's 5 examples per second (docs/design.md section 1)


@dataclass
class SyncResult:
    ticks: np.ndarray  # [K] seconds, the kept frames' times
    picks: dict[str, np.ndarray]  # stream -> [K] index into that stream's stamps (as given)
    n_ticks: int  # ticks on the grid, kept or dropped
    missing: Counter = field(default_factory=Counter)  # stream -> ticks that lacked it (one tick may lack several)

    @property
    def n_kept(self) -> int:
        return len(self.ticks)

    @property
    def n_dropped(self) -> int:
        return self.n_ticks - self.n_kept


def nearest(stamps: np.ndarray, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per tick: index of the nearest stamp (in ``stamps``' own order) and its distance (s)."""
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    hi = np.clip(np.searchsorted(s, ticks), 0, len(s) - 1)
    lo = np.clip(hi - 1, 0, len(s) - 1)
    use_lo = np.abs(ticks - s[lo]) <= np.abs(s[hi] - ticks)  # ties go to the earlier message
    idx = np.where(use_lo, lo, hi)
    return order[idx], np.abs(s[idx] - ticks)


def synchronise(stamps: dict[str, np.ndarray], rate_hz: float = RATE_HZ, tolerance_s: float = 0.06) -> SyncResult:
    """Match every stream to a ``rate_hz`` grid spanning the recording (first to last message
    of any stream), so frames lost at the start, the end or in gaps are counted too."""
    if not 0 < tolerance_s < 0.5 / rate_hz:
        raise ValueError(f"sync tolerance {tolerance_s} s: expected 0 < tolerance < half the tick period "
                         f"({0.5 / rate_hz:g} s at {rate_hz:g} Hz), so no message serves two frames")
    empty = [name for name, s in stamps.items() if len(s) == 0]
    if empty:
        raise ValueError(f"stream(s) {empty}: no messages to synchronise")
    t0 = min(float(np.min(s)) for s in stamps.values())
    t1 = max(float(np.max(s)) for s in stamps.values())
    ticks = t0 + np.arange(int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1) / rate_hz
    ok = np.ones(len(ticks), dtype=bool)
    picks, missing = {}, Counter()
    for name, s in stamps.items():
        idx, dist = nearest(np.asarray(s, dtype=np.float64), ticks)
        hit = dist <= tolerance_s
        missing[name] = int((~hit).sum())
        picks[name], ok = idx, ok & hit
    return SyncResult(ticks=ticks[ok], picks={k: v[ok] for k, v in picks.items()}, n_ticks=len(ticks),
                      missing=+missing)
