"""Number formatting shared by the report views."""

from __future__ import annotations

import math


def number(value: float) -> str:
    """Six significant digits; an unbounded half-width or interval end as ±∞."""
    if math.isinf(value):
        return "∞" if value > 0 else "-∞"
    return f"{value:.6g}"
