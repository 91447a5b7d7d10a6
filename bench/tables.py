"""Markdown tables and number formatting for the benchmark report."""

from __future__ import annotations

import math
from typing import Sequence


def fmt(x, digits: int = 3) -> str:
    """A number with ``digits`` significant digits (integers above that stay whole); '-' for None/NaN."""
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    if isinstance(x, bool):
        return "yes" if x else "no"
    x = float(x)
    if math.isnan(x) or math.isinf(x):
        return "-"
    if x == 0:
        return "0"
    mag = math.floor(math.log10(abs(x)))
    if mag >= digits - 1:
        return f"{x:,.0f}"
    decimals = max(0, digits - 1 - mag)
    return f"{x:.{decimals}f}"


def fmt_spread(med, lo, hi, digits: int = 3) -> str:
    """'median (min-max)'."""
    if med is None:
        return "-"
    return f"{fmt(med, digits)} ({fmt(lo, digits)}-{fmt(hi, digits)})"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence], align: str | None = None) -> str:
    """A GitHub markdown table; cells are formatted with ``fmt`` unless already strings.

    Args:
        align: one character per column, 'l' or 'r' (default: first column left, the rest right).
    """
    n = len(header)
    align = align or ("l" + "r" * (n - 1))
    if len(align) != n:
        raise ValueError(f"align: expected {n} characters, got {len(align)}")
    for r in rows:
        if len(r) != n:
            raise ValueError(f"row {list(r)!r}: expected {n} cells")
    sep = ["---:" if a == "r" else "---" for a in align]
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "| " + " | ".join(sep) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in r) + " |")
    return "\n".join(lines)


TRIAL_COLUMNS = {"streams": "streams", "admitted": "admitted", "refused": "refused", "p50_ms": "p50 ms",
                 "p90_ms": "p90 ms", "p99_ms": "p99 ms", "worst_stream_p99_ms": "worst stream p99 ms",
                 "min_stream_fps": "slowest stream frames/s", "errors": "errors", "server_cpu_cores": "server CPU cores",
                 "server_cpu_ms_per_frame": "server CPU ms per frame", "passed": "verdict"}


def trial_table(trials: Sequence[dict], keys: Sequence[str], number=lambda key, v: fmt(v), align: str | None = None) -> str:
    """One row per real-time stream load (``bench.e2e.grpc_trial``): the ``keys`` of ``TRIAL_COLUMNS``,
    counts as they are, other numbers through ``number(key, value)``, ``passed`` as the verdict."""
    def cell(t: dict, k: str) -> str:
        v = t.get(k)
        if k == "passed":
            return "pass" if v else "fail"
        return str(v) if k in ("streams", "admitted", "refused", "errors") else number(k, v)

    return markdown_table([TRIAL_COLUMNS[k] for k in keys], [[cell(t, k) for k in keys] for t in trials], align)
