"""Rates with their 95 % Wilson score intervals, and the grouping of run records into tables."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

Z95 = 1.959963984540054
"""The two-sided 95 % normal quantile."""


def wilson_interval(passed: int, runs: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of `passed` successes in `runs` trials (Wilson 1927; Newcombe 1998).

    (0, 1) for no runs: nothing is known. Unlike the normal approximation it stays inside [0, 1] and
    is not empty at 0 or n successes, which is where a sign-off rate lives.
    """
    if runs < 0 or not 0 <= passed <= runs:
        raise ValueError(f"need 0 <= passed <= runs, got {passed} of {runs}")
    if runs == 0:
        return 0.0, 1.0
    p = passed / runs
    z2 = z * z
    centre = p + z2 / (2 * runs)
    half = z * math.sqrt(p * (1 - p) / runs + z2 / (4 * runs * runs))
    denom = 1 + z2 / runs
    return max(0.0, (centre - half) / denom), min(1.0, (centre + half) / denom)


def rate_row(key: str, records: list[dict[str, Any]], required_rate: float | None) -> dict[str, Any]:
    """One table row: runs, passed, rate, ci95 and, with a required rate, whether the LOWER bound meets it.

    Inconclusive runs (the testbed failed, not the rover) are counted apart and left out of the rate."""
    inconclusive = sum(1 for r in records if r.get("inconclusive"))
    runs = len(records) - inconclusive
    passed = sum(1 for r in records if r["passed"])
    lo, hi = wilson_interval(passed, runs)
    return {
        "id": key,
        "runs": runs,
        "passed": passed,
        "inconclusive": inconclusive,
        "rate": passed / runs if runs else None,
        "ci95": [lo, hi],
        "required_rate": required_rate,
        "meets": None if required_rate is None else lo >= required_rate,
    }


def group(
    records: Iterable[dict[str, Any]],
    key: Callable[[dict[str, Any]], str],
    required: Callable[[str], float | None] = lambda _key: None,
) -> list[dict[str, Any]]:
    """Rows of `rate_row`, one per distinct key, in first-seen order."""
    buckets: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        buckets.setdefault(key(record), []).append(record)
    return [rate_row(k, rs, required(k)) for k, rs in buckets.items()]
