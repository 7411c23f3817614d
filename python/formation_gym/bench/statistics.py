"""Statistics of the bench: per (family, controller) rates with Wilson intervals and means with
normal 95% confidence intervals."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["MEAN_METRICS", "RATES", "mean_ci", "wilson", "summarize"]

#: Metrics summarised as mean +- 95% CI (time_to_converge over converged episodes only).
MEAN_METRICS: tuple[str, ...] = (
    "min_clearance",
    "formation_error_peak",
    "formation_error_final",
    "centroid_error_final",
    "time_to_converge",
    "path_length",
    "control_effort",
    "assumption_violation_time",
)

#: Rates summarised with a Wilson interval: summary key -> whether a row counts.
RATES: dict[str, Any] = {
    "success_rate": lambda r: bool(r["success"]),
    "safe_success_rate": lambda r: bool(r["safe_success"]),
    "collision_rate": lambda r: r["collisions"] > 0,
    "assumption_violation_rate": lambda r: r["assumption_violations"] > 0,
}


def mean_ci(xs: Sequence[float | None]) -> tuple[float, float, int]:
    """Mean, the half-width of its 95% normal CI, and the count, over the finite values
    (None and non-finite values are left out; nan with fewer than 1 or 2 values).

    Example:
        >>> from formation_gym.bench.statistics import mean_ci
        >>> m, h, n = mean_ci([1.0, 2.0, 3.0, None])
        >>> m, round(h, 3), n
        (2.0, 1.132, 3)
    """
    v = [x for x in xs if x is not None and math.isfinite(x)]
    n = len(v)
    if n == 0:
        return math.nan, math.nan, 0
    m = math.fsum(v) / n
    if n < 2:
        return m, math.nan, n
    sd = math.sqrt(math.fsum((x - m) ** 2 for x in v) / (n - 1))
    return m, 1.96 * sd / math.sqrt(n), n


def wilson(k: int, n: int) -> tuple[float, float, float]:
    """Rate ``k / n`` and its 95% Wilson score interval (nan for n = 0).

    Example:
        >>> from formation_gym.bench.statistics import wilson
        >>> tuple(round(x, 3) for x in wilson(8, 10))
        (0.8, 0.49, 0.943)
    """
    if n == 0:
        return math.nan, math.nan, math.nan
    z = 1.96
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return p, max(0.0, c - h), min(1.0, c + h)


def summarize(rows: Sequence[dict]) -> list[dict]:
    """One dict per (family, controller), in order of first appearance: ``family``,
    ``controller``, ``episodes``, the ``RATES`` as (rate, low, high), the ``MEAN_METRICS`` as
    (mean, half-width, count), and ``errors`` (episodes that stopped early)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["family"], r["controller"]), []).append(r)
    out = []
    for (fam, ctrl), rs in groups.items():
        s: dict[str, Any] = {"family": fam, "controller": ctrl, "episodes": len(rs)}
        for key, counts in RATES.items():
            s[key] = wilson(sum(1 for r in rs if counts(r)), len(rs))
        for m in MEAN_METRICS:
            s[m] = mean_ci([r[m] for r in rs])
        s["errors"] = sum(bool(r["error"]) for r in rs)
        out.append(s)
    return out
