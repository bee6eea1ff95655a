"""Small-sample statistics for comparing runs across seeds, with no dependency beyond the stdlib.

Example:
    >>> round(student_t_sf(2.228, 10), 3)  # the two-sided 5% point of t with 10 dof
    0.025
    >>> t, p = welch_t_test([5.0, 6.0, 7.0], [1.0, 2.0, 3.0])
    >>> round(t, 3), round(p, 3)
    (4.899, 0.008)
    >>> lo, hi = welch_ci([5.0, 6.0, 7.0], [1.0, 2.0, 3.0])  # 4 ± t_.975(4) sqrt(2/3)
    >>> round(lo, 2), round(hi, 2)
    (1.73, 6.27)
    >>> bootstrap_ci([1.0, 2.0, 3.0, 4.0], seed=0)
    (1.5, 3.5)
    >>> area_under_curve([(0, 0.0), (10, 1.0), (20, 1.0)])
    0.75
    >>> seeds_for_power(sd=1.0, delta=1.0)  # 2 (2.04 + 0.85)^2 = 16.7 at 32 dof
    17
"""

from __future__ import annotations

import math
import random
import statistics
from collections.abc import Callable, Sequence

__all__ = [
    "area_under_curve",
    "bootstrap_ci",
    "seeds_for_power",
    "student_t_quantile",
    "student_t_sf",
    "welch_ci",
    "welch_t_test",
]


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


def _check_finite(*samples: Sequence[float]) -> None:
    bad = [x for sample in samples for x in sample if not math.isfinite(x)]
    if bad:
        raise ValueError(f"the values must be finite numbers, got {bad[:3]}")


def _welch_parts(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """``mean(a) - mean(b)``, its squared standard error and Welch-Satterthwaite's degrees of
    freedom (NaN where neither sample spreads)."""
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"Welch's test needs 2 values per sample, got {len(a)} and {len(b)}")
    _check_finite(a, b)
    va, vb = statistics.variance(a), statistics.variance(b)
    se2 = va / len(a) + vb / len(b)
    diff = statistics.fmean(a) - statistics.fmean(b)
    if se2 == 0:
        return diff, 0.0, math.nan
    dof = se2**2 / ((va / len(a)) ** 2 / (len(a) - 1) + (vb / len(b)) ** 2 / (len(b) - 1))
    return diff, se2, dof


def welch_t_test(
    a: Sequence[float], b: Sequence[float], alternative: str = "two-sided"
) -> tuple[float, float]:
    """Welch's t statistic and p-value of ``mean(a) - mean(b)``.

    Args:
        a, b: samples of at least 2 values each.
        alternative: ``"two-sided"``, ``"greater"`` (mean(a) > mean(b)) or ``"less"``.

    Raises:
        ValueError: fewer than 2 values in a sample, a value not finite, or an unknown
            alternative.
    """
    diff, se2, dof = _welch_parts(a, b)
    if se2 == 0:
        t = math.copysign(math.inf, diff) if diff else 0.0
        p_greater = 0.0 if diff > 0 else (1.0 if diff < 0 else 0.5)
    else:
        t = diff / math.sqrt(se2)
        p_greater = student_t_sf(t, dof)
    if alternative == "greater":
        return t, p_greater
    if alternative == "less":
        return t, 1.0 - p_greater
    if alternative == "two-sided":
        return t, min(1.0, 2 * min(p_greater, 1.0 - p_greater))
    raise ValueError(f"alternative must be two-sided, greater or less, got {alternative!r}")


def welch_ci(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """Welch's confidence interval of ``mean(a) - mean(b)``: the differences that his two-sided
    test at ``1 - level`` would not reject.

    Its farther end from 0, ``max(|lo|, |hi|)``, is the largest difference the data cannot
    rule out: read an interval that holds 0 as "no difference larger than this", not as
    "equal".

    Raises:
        ValueError: fewer than 2 values in a sample, a value not finite, or ``level`` outside
            (0, 1).
    """
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    diff, se2, dof = _welch_parts(a, b)
    if se2 == 0:
        return diff, diff
    half = student_t_quantile((1 + level) / 2, dof) * math.sqrt(se2)
    return diff - half, diff + half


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


def student_t_quantile(q: float, dof: float) -> float:
    """The ``q`` quantile of Student's t with ``dof`` degrees of freedom (bisection on the sf).

    Raises:
        ValueError: ``q`` outside (0, 1) or ``dof`` not > 0.
    """
    if not 0 < q < 1:
        raise ValueError(f"q must lie in (0, 1), got {q}")
    if not dof > 0:
        raise ValueError(f"dof must be > 0, got {dof}")
    lo, hi = -1.0, 1.0
    while student_t_sf(lo, dof, steps=2_000) < 1 - q:
        lo *= 2
    while student_t_sf(hi, dof, steps=2_000) > 1 - q:
        hi *= 2
    for _ in range(60):
        mid = (lo + hi) / 2
        if student_t_sf(mid, dof, steps=2_000) > 1 - q:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def seeds_for_power(
    sd: float,
    delta: float,
    alpha: float = 0.05,
    power: float = 0.8,
    sd_other: float | None = None,
) -> float:
    """Seeds per arm for Welch's two-sided test at ``alpha`` to see a difference ``delta`` with
    probability ``power``, when one arm's seeds spread with standard deviation ``sd`` and the
    other's with ``sd_other`` (default: ``sd``).

    The smallest ``n`` with ``n >= (t_{1-alpha/2} + t_power)^2 (sd^2 + sd_other^2) / delta^2``,
    the t quantiles taken at the Welch-Satterthwaite degrees of freedom of two arms of ``n``
    seeds with these spreads (``2 n - 2`` for equal ones): the usual approximation of the t
    test's power. ``inf`` when ``delta`` is 0 (no budget decides a null difference); 2 when
    neither arm spreads (Welch's test then decides any difference).

    Raises:
        ValueError: a spread negative or not finite, ``delta`` not finite, or ``alpha`` /
            ``power`` outside (0, 1).
    """
    sd_other = sd if sd_other is None else sd_other
    for name, value in (("sd", sd), ("sd_other", sd_other)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
    if not math.isfinite(delta):
        raise ValueError(f"delta must be finite, got {delta}")
    if not (0 < alpha < 1 and 0 < power < 1):
        raise ValueError(f"alpha and power must lie in (0, 1), got {alpha} and {power}")
    if delta == 0:
        return math.inf
    va, vb = sd**2, sd_other**2
    if va + vb == 0:
        return 2
    ratio = (va + vb) / delta**2
    dof_per_seed = (va + vb) ** 2 / (va**2 + vb**2)  # Welch's dof / (n - 1), in [1, 2]
    normal = statistics.NormalDist()
    # the normal quantiles are smaller than any t's: their bound is a lower one to count up from
    n = max(2, math.ceil(ratio * (normal.inv_cdf(1 - alpha / 2) + normal.inv_cdf(power)) ** 2))
    while True:
        dof = dof_per_seed * (n - 1)
        z = student_t_quantile(1 - alpha / 2, dof) + student_t_quantile(power, dof)
        if n >= ratio * z**2 - 1e-9:
            return n
        n += 1
