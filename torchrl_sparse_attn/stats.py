"""Small-sample statistics for comparing runs across seeds, with no dependency beyond the stdlib.

Example:
    >>> round(student_t_sf(2.228, 10), 3)  # the two-sided 5% point of t with 10 dof
    0.025
    >>> t, p = welch_t_test([5.0, 6.0, 7.0], [1.0, 2.0, 3.0])
    >>> round(t, 3), round(p, 3)
    (4.899, 0.008)
    >>> bootstrap_ci([1.0, 2.0, 3.0, 4.0], seed=0)
    (1.5, 3.5)
    >>> area_under_curve([(0, 0.0), (10, 1.0), (20, 1.0)])
    0.75
"""

from __future__ import annotations

import math
import random
import statistics
from collections.abc import Callable, Sequence

__all__ = ["area_under_curve", "bootstrap_ci", "student_t_sf", "welch_t_test"]


def student_t_sf(t: float, dof: float, steps: int = 20_000) -> float:
    """``P(T > t)`` for Student's t with ``dof`` degrees of freedom (Simpson's rule)."""
    if not dof > 0:
        raise ValueError(f"dof must be > 0, got {dof}")
    c = math.exp(math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2)) / math.sqrt(dof * math.pi)

    def pdf(x: float) -> float:
        return c * (1 + x * x / dof) ** (-(dof + 1) / 2)

    a = abs(t)
    h = a / steps
    area = pdf(0) + pdf(a) + sum((4 if k % 2 else 2) * pdf(k * h) for k in range(1, steps))
    half = area * h / 3  # P(0 < T < |t|)
    return 0.5 - half if t >= 0 else 0.5 + half


def welch_t_test(
    a: Sequence[float], b: Sequence[float], alternative: str = "two-sided"
) -> tuple[float, float]:
    """Welch's t statistic and p-value of ``mean(a) - mean(b)``.

    Args:
        a, b: samples of at least 2 values each.
        alternative: ``"two-sided"``, ``"greater"`` (mean(a) > mean(b)) or ``"less"``.

    Raises:
        ValueError: fewer than 2 values in a sample, or an unknown alternative.
    """
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"Welch's test needs 2 values per sample, got {len(a)} and {len(b)}")
    va, vb = statistics.variance(a), statistics.variance(b)
    se2 = va / len(a) + vb / len(b)
    diff = statistics.fmean(a) - statistics.fmean(b)
    if se2 == 0:
        t = math.copysign(math.inf, diff) if diff else 0.0
        p_greater = 0.0 if diff > 0 else (1.0 if diff < 0 else 0.5)
    else:
        t = diff / math.sqrt(se2)
        dof = se2**2 / ((va / len(a)) ** 2 / (len(a) - 1) + (vb / len(b)) ** 2 / (len(b) - 1))
        p_greater = student_t_sf(t, dof)
    if alternative == "greater":
        return t, p_greater
    if alternative == "less":
        return t, 1.0 - p_greater
    if alternative == "two-sided":
        return t, min(1.0, 2 * min(p_greater, 1.0 - p_greater))
    raise ValueError(f"alternative must be two-sided, greater or less, got {alternative!r}")


def bootstrap_ci(
    values: Sequence[float],
    stat: Callable[[Sequence[float]], float] = statistics.fmean,
    level: float = 0.95,
    n: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over resamples of ``values`` (with replacement).

    With few seeds the interval is narrow where it should not be: it can never leave the range
    of the values. Read it with the number of seeds.
    """
    values = [v for v in values if v == v]
    if not values:
        return math.nan, math.nan
    rng = random.Random(seed)
    k = len(values)
    boots = sorted(stat([values[rng.randrange(k)] for _ in range(k)]) for _ in range(n))
    lo = boots[int((1 - level) / 2 * (n - 1))]
    hi = boots[int((1 + level) / 2 * (n - 1))]
    return lo, hi


def area_under_curve(curve: Sequence[tuple[float, float]]) -> float:
    """Trapezoid area under ``(x, y)`` points divided by the x range: the curve's mean level."""
    pts = sorted(curve)
    if len(pts) < 2:
        return pts[0][1] if pts else math.nan
    area = sum((x1 - x0) * (y0 + y1) / 2 for (x0, y0), (x1, y1) in zip(pts, pts[1:]))
    return area / (pts[-1][0] - pts[0][0])
