"""Timing helpers: device synchronisation and robust summaries of per-step times.

All times are wall-clock milliseconds [ms] measured with `time.perf_counter`.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Sequence

import numpy as np
import warp as wp


def synchronize(device: str) -> None:
    """Wait until every queued launch and copy of `device` has finished (no-op cost on CPU)."""
    wp.synchronize_device(device)


def summarize(samples_ms: Sequence[float]) -> dict:
    """Median, 5th, 95th and 99th percentile, mean, min and max of `samples_ms` [ms], plus the count.

    Percentiles use linear interpolation (NumPy's default), so ``p5 <= median <= p95`` always.
    An empty input gives NaN statistics and count 0.
    """
    a = np.asarray(samples_ms, dtype=np.float64)
    if a.size == 0:
        nan = math.nan
        return {"count": 0, "median_ms": nan, "p5_ms": nan, "p95_ms": nan, "p99_ms": nan, "mean_ms": nan,
                "min_ms": nan, "max_ms": nan}
    p5, med, p95, p99 = np.percentile(a, [5.0, 50.0, 95.0, 99.0])
    return {"count": int(a.size), "median_ms": float(med), "p5_ms": float(p5), "p95_ms": float(p95),
            "p99_ms": float(p99), "mean_ms": float(a.mean()), "min_ms": float(a.min()), "max_ms": float(a.max())}


def time_calls(fn: Callable[[], object], device: str, count: int, *, budget_s: float = math.inf,
               min_count: int = 3, after: Callable[[], object] | None = None) -> list[float]:
    """Time `count` calls of `fn`, synchronising `device` before and after each one; `after`
    (if given) runs after each timed call, outside the timed span (for read-backs).

    Stops early once `budget_s` wall seconds [s] have been spent and at least `min_count` calls
    were timed. Returns the per-call times [ms].
    """
    out: list[float] = []
    start = time.perf_counter()
    for _ in range(int(count)):
        synchronize(device)
        t = time.perf_counter()
        fn()
        synchronize(device)
        out.append(1e3 * (time.perf_counter() - t))
        if after is not None:
            after()
        if len(out) >= min_count and time.perf_counter() - start > budget_s:
            break
    return out


def interleaved(fns: dict[str, Callable[[], object]], device: str, rounds: int, per_round: int) -> dict[str, list[float]]:
    """Time several alternatives in alternating blocks of `per_round` calls, `rounds` times, so
    slow drifts of a shared machine hit every alternative alike. Returns per-call times [ms]."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(int(rounds)):
        for name, fn in fns.items():
            out[name] += time_calls(fn, device, per_round)
    return out
