"""Small statistics for noisy timings: medians with spread, percentiles, interleaved repeats."""

from __future__ import annotations

import math
import time
from typing import Callable, Sequence


def median(xs: Sequence[float]) -> float:
    """Median of a non-empty sequence (mean of the two middle values for an even count)."""
    s = sorted(float(x) for x in xs)
    if not s:
        return float("nan")
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def percentile(xs: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) with linear interpolation between order statistics (numpy's default)."""
    s = sorted(float(x) for x in xs)
    if not s:
        return float("nan")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile: q must be in [0, 100], got {q}")
    pos = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def spread(xs: Sequence[float]) -> tuple[float, float, float]:
    """(median, min, max)."""
    s = [float(x) for x in xs]
    return (median(s), min(s), max(s)) if s else (float("nan"),) * 3


def time_calls(fn: Callable[[], object], repeats: int, min_seconds: float = 0.0, warmup: int = 1) -> list[float]:
    """Seconds per call of ``fn``: ``warmup`` untimed calls, then at least ``repeats`` timed calls
    and at least ``min_seconds`` in total (one timing per call, time.perf_counter)."""
    for _ in range(warmup):
        fn()
    out: list[float] = []
    start = time.perf_counter()
    while len(out) < repeats or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def per_call(fn: Callable[[], object], seconds: float) -> float:
    """Median seconds per call of ``fn`` over at least one call and ``seconds`` in total (no warm-up)."""
    return median(time_calls(fn, repeats=1, min_seconds=seconds, warmup=0))


def interleave(cases: dict[str, Callable[[], float]], rounds: int) -> dict[str, list[float]]:
    """Run each case once per round, in turn (A B C A B C ...), so that a drift of the machine's
    speed hits every case alike; each case returns one measurement. Returns the lists per case."""
    out: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(rounds):
        for name, fn in cases.items():
            out[name].append(float(fn()))
    return out
