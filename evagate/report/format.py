"""Number formatting shared by the report views."""

from __future__ import annotations

import math


def number(value: float) -> str:
    """Six significant digits; an unbounded half-width or interval end as ±∞."""
    if math.isinf(value):
        return "∞" if value > 0 else "-∞"
    return f"{value:.6g}"


def plural(count: int, noun: str) -> str:
    """`1 candidate`, `2 candidates`."""
    return f"{count} {noun}" if count == 1 else f"{count} {noun}s"


def compared(value: float, threshold: float) -> tuple[str, str]:
    """`value` and `threshold` as text for a comparison: six significant digits where they differ
    there, more where six would print one number on both sides of a `>` (0.9999999 is not 1)."""
    for digits in (6, 10, 17):
        shown = f"{value:.{digits}g}", f"{threshold:.{digits}g}"
        if shown[0] != shown[1] or value == threshold:
            return shown
    return shown
