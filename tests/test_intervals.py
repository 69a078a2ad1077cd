"""Intervals over episodes and over training runs (:mod:`sawam.intervals`), against textbook values."""
import math

import pytest

from sawam.intervals import excess_sd, mean_interval, t_quantile, welch_interval, wilson_interval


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
