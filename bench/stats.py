"""Statistics for noisy timings (medians with spread, percentiles, interleaved repeats), the markdown
tables and number formatting of every report, and its files (``write_outputs``)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np


def median(xs: Sequence[float]) -> float:
    """Median (mean of the two middle values for an even count); NaN for none."""
    return float(np.median(np.asarray(xs, dtype=float))) if len(xs) else float("nan")


def percentile(xs: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100), linear between order statistics (numpy's default); NaN for none."""
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile: q must be in [0, 100], got {q}")
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else float("nan")


def spread(xs: Sequence[float]) -> tuple[float, float, float]:
    """(median, min, max)."""
    s = [float(x) for x in xs]
    return (median(s), min(s), max(s)) if s else (float("nan"),) * 3


def time_calls(fn: Callable[[], object], repeats: int, min_seconds: float = 0.0, warmup: int = 1) -> list[float]:
    """Seconds per call of ``fn``: ``warmup`` untimed calls, then at least ``repeats`` timed calls and
    at least ``min_seconds`` in total."""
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


def interleave(cases: dict, rounds: int) -> dict[object, list[float]]:
    """Each case once per round, in turn (A B C A B C ...), so that a drift of the machine's speed hits
    every case alike; each returns one measurement."""
    out: dict = {k: [] for k in cases}
    for _ in range(rounds):
        for name, fn in cases.items():
            out[name].append(float(fn()))
    return out


def fmt(x, digits: int = 3) -> str:
    """A number with ``digits`` significant digits (integers above that stay whole); '-' for None/NaN."""
    if x is None or isinstance(x, str):
        return "-" if x is None else x
    if isinstance(x, bool):
        return "yes" if x else "no"
    x = float(x)
    if math.isnan(x) or math.isinf(x):
        return "-"
    if x == 0:
        return "0"
    mag = math.floor(math.log10(abs(x)))
    return f"{x:,.0f}" if mag >= digits - 1 else f"{x:.{max(0, digits - 1 - mag)}f}"


def fmt_spread(med, lo, hi, digits: int = 3) -> str:
    """'median (min-max)'."""
    return "-" if med is None else f"{fmt(med, digits)} ({fmt(lo, digits)}-{fmt(hi, digits)})"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence], align: str | None = None) -> str:
    """A GitHub markdown table, cells through ``fmt`` unless already strings; ``align``: 'l' or 'r' per
    column (default: the first left, the rest right)."""
    n, align = len(header), align or ("l" + "r" * (len(header) - 1))
    if len(align) != n or any(len(r) != n for r in rows):
        raise ValueError(f"expected {n} alignment characters and cells in every row")
    lines = ["| " + " | ".join(str(h) for h in header) + " |",
             "| " + " | ".join("---:" if a == "r" else "---" for a in align) + " |"]
    lines += ["| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def write_outputs(out: Path, name: str, result: dict, md: str, indent: int = 2, md_name: str = "") -> list[Path]:
    """``out/NAME.json`` (every number) and ``out/NAME.md`` (the tables; ``md_name``.md); the two paths."""
    Path(out).mkdir(parents=True, exist_ok=True)
    paths = [Path(out) / f"{name}.json", Path(out) / f"{md_name or name}.md"]
    paths[0].write_text(json.dumps(result, indent=indent, default=float) + "\n", encoding="utf-8")
    paths[1].write_text(md, encoding="utf-8")
    return paths
