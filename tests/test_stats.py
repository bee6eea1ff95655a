"""Small-sample statistics against published tables: t quantiles, Welch's test, seeds for power."""

from __future__ import annotations

import math

import pytest

from torchrl_sparse_attn.analysis.stats import (
    seeds_for_power,
    student_t_quantile,
    student_t_sf,
    welch_ci,
    welch_t_test,
)


@pytest.mark.parametrize(
    "q,dof,table",
    # Student's t table (e.g. Fisher & Yates; any statistics textbook)
    [(0.975, 1, 12.706), (0.975, 2, 4.303), (0.975, 10, 2.228), (0.95, 5, 2.015), (0.8, 4, 0.941)],
)
def test_t_quantiles_match_the_table(q, dof, table):
    t = student_t_quantile(q, dof)
    assert t == pytest.approx(table, abs=2e-3)
    assert student_t_sf(t, dof) == pytest.approx(1 - q, abs=1e-4)
    assert student_t_quantile(1 - q, dof) == pytest.approx(-t, abs=1e-6)  # symmetric


def test_welch_matches_a_hand_computation():
    # means 6 and 2, variances 1 and 1, n = 3: t = 4 / sqrt(2/3), dof = 4
    t, p = welch_t_test([5.0, 6.0, 7.0], [1.0, 2.0, 3.0])
    assert t == pytest.approx(4 / math.sqrt(2 / 3))
    assert p == pytest.approx(2 * student_t_sf(t, 4))


@pytest.mark.parametrize("test", [welch_t_test, welch_ci])
def test_welch_refuses_values_that_are_not_finite(test):
    with pytest.raises(ValueError, match=r"finite numbers, got \[inf\]"):
        test([1.0, 2.0, math.inf], [1.0, 2.0])


def test_welch_ci_matches_a_hand_computation_and_inverts_the_test():
    # the case above: 4 ± t_.975(4) sqrt(2/3), t_.975(4) = 2.776 from the t table
    lo, hi = welch_ci([5.0, 6.0, 7.0], [1.0, 2.0, 3.0])
    half = 2.776 * math.sqrt(2 / 3)
    assert (lo, hi) == pytest.approx((4 - half, 4 + half), abs=2e-3)
    # unequal spreads and sizes: each bound is the difference the test rejects at exactly 5%
    a, b = [3.0, 9.0, 4.5, 7.0], [1.0, 1.5, 2.5]
    lo, hi = welch_ci(a, b)
    for bound in (lo, hi):
        assert welch_t_test([x - bound for x in a], b)[1] == pytest.approx(0.05, abs=1e-4)
    wide = welch_ci(a, b, level=0.99)
    assert wide[0] < lo and wide[1] > hi
    assert welch_ci([2.0, 2.0], [1.0, 1.0]) == (1.0, 1.0)  # no spread: the difference itself
    with pytest.raises(ValueError, match="level must lie in"):
        welch_ci(a, b, level=1.0)
    with pytest.raises(ValueError, match="2 values per sample, got 1"):
        welch_ci([1.0], b)


@pytest.mark.parametrize(
    "effect,exact",
    # seeds per arm of the two-sided two-sample t test, α = 0.05, power 0.8, from the exact
    # noncentral t (G*Power; Cohen 1988, Table 2.4.1): the approximation lands on them
    [(0.5, 64), (0.8, 26), (1.0, 17), (1.2, 12), (2.0, 6)],
)
def test_seeds_for_power_matches_the_exact_t_test_figures(effect, exact):
    assert seeds_for_power(sd=1.0, delta=effect) == exact
    # only the ratio matters, and the sign of the difference does not
    assert seeds_for_power(sd=3.0, delta=-3.0 * effect) == exact


def test_seeds_for_power_with_unequal_spreads_follows_welchs_dof():
    # equal spreads given apart are the equal-spread case
    assert seeds_for_power(1.0, 1.0, sd_other=1.0) == seeds_for_power(1.0, 1.0) == 17
    # one arm without spread: Welch's test has n - 1 degrees of freedom (not 2 n - 2), and
    # n >= (t_.975(n - 1) + t_.8(n - 1))^2 (1 + 0) / 2^2 from the t table: n = 4 fails,
    # (3.182 + 0.978)^2 / 4 = 4.33 > 4; n = 5 holds, (2.776 + 0.941)^2 / 4 = 3.45 <= 5
    assert seeds_for_power(1.0, 2.0, sd_other=0.0) == 5
    assert seeds_for_power(0.0, 2.0, sd_other=1.0) == 5  # symmetric


def test_seeds_for_power_edges_and_errors():
    assert seeds_for_power(1.0, 0.0) == math.inf
    assert seeds_for_power(0.0, 1.0) == 2  # no spread: two seeds decide any difference
    with pytest.raises(ValueError, match="sd_other must be finite and >= 0, got -2"):
        seeds_for_power(1.0, 1.0, sd_other=-2)
    assert seeds_for_power(1.0, 1.0, power=0.9) > seeds_for_power(1.0, 1.0)
    for kwargs, needle in [
        ({"sd": -1.0, "delta": 1.0}, "sd must be finite and >= 0, got -1.0"),
        ({"sd": math.nan, "delta": 1.0}, "sd must be finite"),
        ({"sd": 1.0, "delta": math.inf}, "delta must be finite, got inf"),
        ({"sd": 1.0, "delta": 1.0, "alpha": 0.0}, "alpha and power must lie in"),
        ({"sd": 1.0, "delta": 1.0, "power": 1.0}, "alpha and power must lie in"),
    ]:
        with pytest.raises(ValueError, match=needle):
            seeds_for_power(**kwargs)
    with pytest.raises(ValueError, match="q must lie in"):
        student_t_quantile(1.0, 3)
    with pytest.raises(ValueError, match="dof must be > 0"):
        student_t_quantile(0.5, 0)
