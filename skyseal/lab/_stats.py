"""Percentiles and small summaries for benches and the demo's report.

One :func:`pct` with the two rank rules the reports have always used:
``linear`` (the benches: linear interpolation between closest ranks, as
``numpy.percentile``'s default) and ``floor`` (the flight demo: the sample at
index ``floor(p/100 * n)``, capped at the last one, never an interpolated value).
Changing a report's rule would change its numbers, so each caller names its own.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Literal, TypeVar

__all__ = ["median", "nan_to_none", "pct"]

_T = TypeVar("_T")

Rule = Literal["linear", "floor"]


def pct(values: Iterable[float], p: float, *, rule: Rule = "linear") -> float:
    """The ``p``-th percentile (0..100) of ``values``; NaN when there are none.

    Args:
        values: the samples, in any order.
        p: the percentile, 0 to 100.
        rule: ``linear`` interpolates between the closest ranks; ``floor`` takes
            the sample at index ``floor(p / 100 * n)`` (capped at ``n - 1``).

    Returns:
        The percentile, or ``math.nan`` for no samples.
    """
    xs = sorted(values)
    if not xs:
        return math.nan
    if rule == "floor":
        return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]
    k = (len(xs) - 1) * p / 100
    lo = math.floor(k)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def median(values: Iterable[float]) -> float:
    """:func:`pct` at 50 (linear): the mean of the middle two for an even count."""
    return pct(values, 50)


def nan_to_none(value: _T) -> _T | None:
    """``value``, or ``None`` for a float NaN (strict JSON has no NaN)."""
    return None if isinstance(value, float) and math.isnan(value) else value
