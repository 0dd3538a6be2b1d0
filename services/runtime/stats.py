"""Summary statistics shared by every benchmark (one definition of p99)."""

from __future__ import annotations

import math
from typing import Iterable


def percentile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolated percentile (numpy's default method) of sorted data."""
    if not sorted_values:
        return math.nan
    pos = (len(sorted_values) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = math.ceil(pos)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


def summary(values: Iterable[float], ndigits: int = 3) -> dict[str, float | int]:
    """``{"n", "median", "p99", "max"}`` of a sample (NaN figures when empty)."""
    data = sorted(values)
    return {
        "n": len(data),
        "median": round(percentile(data, 50), ndigits),
        "p99": round(percentile(data, 99), ndigits),
        "max": round(data[-1], ndigits) if data else math.nan,
    }
