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
