"""Intervals over episodes and over training runs (:mod:`sawam.intervals`), against textbook values."""
import math

import pytest

from sawam.intervals import (
    excess_sd,
    holm,
    mean_interval,
    paired_t_p,
    t_p_value,
    t_quantile,
    welch_interval,
    welch_p,
    wilson_interval,
)


@pytest.mark.parametrize("df, expected", [(1, 12.7062), (2, 4.3027), (4, 2.7764), (10, 2.2281), (30, 2.0423)])
def test_t_quantile_matches_the_tables(df, expected):
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=1e-4)


def test_t_quantile_tends_to_the_normal_and_refuses_bad_arguments():
    assert t_quantile(0.975, 1e6) == pytest.approx(1.95996, abs=1e-4)
    assert t_quantile(0.95, 5) == pytest.approx(2.0150, abs=1e-4)
    assert t_quantile(0.6, 3) < t_quantile(0.9, 3) < t_quantile(0.99, 3)
    for q, df in [(0.5, 3), (1.0, 3), (0.975, 0.5)]:
        with pytest.raises(ValueError, match="t_quantile"):
            t_quantile(q, df)


def test_mean_interval_is_students_t_over_runs():
    m, lo, hi = mean_interval([0.75, 0.63, 0.37])
    sd = math.sqrt(((0.75 - m) ** 2 + (0.63 - m) ** 2 + (0.37 - m) ** 2) / 2)
    assert m == pytest.approx(0.5833333)
    assert (hi - m) == pytest.approx(4.3027 * sd / math.sqrt(3), rel=1e-4) and (m - lo) == pytest.approx(hi - m)
    with pytest.raises(ValueError, match="two or more runs"):
        mean_interval([0.5])


def test_welch_interval_uses_satterthwaite_degrees_of_freedom():
    a, b = [0.40, 0.50, 0.45], [0.20, 0.30]
    d, lo, hi = welch_interval(a, b)
    va, vb = 0.0025 / 3, 0.005 / 2  # sample variance / n
    df = (va + vb) ** 2 / (va ** 2 / 2 + vb ** 2 / 1)
    assert d == pytest.approx(0.2) and hi - d == pytest.approx(t_quantile(0.975, df) * math.sqrt(va + vb))
    assert welch_interval([0.3, 0.3], [0.1, 0.1]) == pytest.approx((0.2, 0.2, 0.2))
    with pytest.raises(ValueError, match="per group"):
        welch_interval([0.3], [0.1, 0.2])


def test_excess_sd_removes_binomial_noise():
    """Runs that differ only by episode noise have no excess spread; runs 40 points apart have about 20 points."""
    assert excess_sd([50, 52, 48], [100, 100, 100]) == 0.0
    e = excess_sd([300, 700], [1000, 1000])
    assert 0.27 < e < 0.2829  # sd of (0.3, 0.7) is 0.2828, less a little binomial noise
    with pytest.raises(ValueError, match="excess_sd"):
        excess_sd([3], [10])


def test_wilson_interval_is_unchanged():
    lo, hi = wilson_interval(112, 150)
    assert (round(lo, 3), round(hi, 3)) == (0.672, 0.810)


@pytest.mark.parametrize("df, t", [(1, 12.7062), (2, 4.3027), (4, 2.7764), (10, 2.2281), (4, 2.1318)])
def test_t_p_value_inverts_the_tables(df, t):
    """Two-sided p at the tabulated 97.5% (and 95% for df 4) quantiles."""
    expected = 0.10 if t == 2.1318 else 0.05
    assert t_p_value(t, df) == pytest.approx(expected, abs=2e-5)
    assert t_p_value(-t, df) == t_p_value(t, df)
    assert t_p_value(0.0, df) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="t_p_value"):
        t_p_value(1.0, 0.5)


def test_paired_and_welch_p_agree_with_their_intervals():
    """p < 0.05 exactly when the 95% interval of the same test excludes 0; p = 0.05 where a bound touches 0."""
    a, b = [0.79, 0.75, 0.50], [0.75, 0.62, 0.38]
    d, lo, hi = mean_interval([x - y for x, y in zip(a, b)])
    assert lo < 0 < hi and 0.05 < paired_t_p(a, b) < 0.2
    diffs = [0.10, 0.12, 0.14]  # mean 0.12, sd 0.02: t = 0.12 / (0.02 / sqrt 3) = 10.39 on 2 df
    assert paired_t_p(diffs, [0.0] * 3) == pytest.approx(t_p_value(0.12 / (0.02 / math.sqrt(3)), 2))
    assert paired_t_p(diffs, [0.0] * 3) < 0.01
    shift = mean_interval(diffs)[1]  # moving every difference down by the lower bound puts that bound at 0
    assert paired_t_p([x - shift for x in diffs], [0.0] * 3) == pytest.approx(0.05, abs=1e-6)
    x, y = [0.40, 0.50, 0.45], [0.20, 0.30]
    d, lo, hi = welch_interval(x, y)
    assert lo < 0 < hi and welch_p(x, y) > 0.05
    assert welch_p([v - lo for v in x], y) == pytest.approx(0.05, abs=1e-6)
    assert welch_p([v - lo + 0.01 for v in x], y) < 0.05
    assert paired_t_p([0.3, 0.4], [0.3, 0.4]) == 1.0 and welch_p([0.3, 0.3], [0.1, 0.1]) == 0.0
    with pytest.raises(ValueError, match="paired_t_p"):
        paired_t_p([0.1], [0.2])


def test_holm_matches_a_worked_example():
    """m = 4: sorted 0.005, 0.01, 0.03, 0.04 -> 4x, 3x, 2x, 1x = 0.02, 0.03, 0.06, 0.04 -> monotone 0.06."""
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # capped at 1
    assert holm([0.02]) == pytest.approx([0.02]) and holm([]) == []
    with pytest.raises(ValueError, match="holm"):
        holm([0.1, 1.5])
