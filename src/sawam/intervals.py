"""Confidence intervals of success rates (torch-free: the LIBERO harness uses it too).

Two kinds of interval. Over evaluation episodes of one policy: :func:`wilson_interval` (a binomial rate) and
:func:`mcnemar_exact` (two policies on the same episodes). Over training runs of one recipe:
:func:`mean_interval` (Student t over the runs' success rates), :func:`welch_interval` (the difference of two
recipes' means) and :func:`excess_sd` (the run-to-run spread left after the episodes' binomial noise). The first
kind says what more episodes would settle; only the second says whether another training run would agree.
"""
from __future__ import annotations

import math


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval of a success rate (well-behaved at 0% and 100%)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value of paired binary outcomes: ``only_a`` pairs where only A succeeded,
    ``only_b`` where only B did; under equal success the discordant pairs split as Binomial(n, 1/2)."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def t_quantile(q: float, df: float) -> float:
    """Quantile ``q`` (0.5 < q < 1) of Student's t with ``df`` >= 1 degrees of freedom.

    With ``t = sqrt(df) tan(theta)`` the density becomes ``c cos(theta)^(df-1)`` on ``[0, pi/2)``, with
    ``c = Gamma((df+1)/2) / (sqrt(pi) Gamma(df/2))``: bounded and smooth, so Simpson's rule integrates it to
    ~1e-10, and bisection on ``theta`` inverts ``P(0 < T < t) = q - 1/2``."""
    if not 0.5 < q < 1 or not df >= 1:
        raise ValueError(f"t_quantile: expected 0.5 < q < 1 and df >= 1, got q={q}, df={df}")
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(math.pi)

    def mass(theta: float, n: int = 1000) -> float:  # c * integral_0^theta cos^(df-1), Simpson, n even
        h = theta / n
        f = [math.cos(i * h) ** (df - 1) for i in range(n + 1)]
        return c * h / 3 * (f[0] + f[-1] + 4 * sum(f[1:-1:2]) + 2 * sum(f[2:-1:2]))

    lo, hi = 0.0, math.pi / 2
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if mass(mid) < q - 0.5 else (lo, mid)
    return math.sqrt(df) * math.tan((lo + hi) / 2)


def _mean_var(values) -> tuple[float, float]:
    xs = [float(v) for v in values]
    m = sum(xs) / len(xs)
    return m, sum((x - m) ** 2 for x in xs) / (len(xs) - 1)


def mean_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """``(mean, lo, hi)``: the mean of per-run values (e.g. each training run's success rate) and its Student t
    interval with ``n - 1`` degrees of freedom; it covers run-to-run variance. Needs two or more values."""
    if len(values) < 2:
        raise ValueError(f"mean_interval: needs two or more runs, got {len(values)}")
    m, var = _mean_var(values)
    half = t_quantile((1 + level) / 2, len(values) - 1) * math.sqrt(var / len(values))
    return m, m - half, m + half


def welch_interval(a, b, level: float = 0.95) -> tuple[float, float, float]:
    """``(mean(a) - mean(b), lo, hi)``: Welch's t interval of the difference of two groups' means (runs of two
    recipes), degrees of freedom by Welch-Satterthwaite. Needs two or more values per group."""
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"welch_interval: needs two or more runs per group, got {len(a)} and {len(b)}")
    (ma, va), (mb, vb) = _mean_var(a), _mean_var(b)
    sa, sb = va / len(a), vb / len(b)
    d = ma - mb
    if sa + sb == 0:
        return d, d, d
    df = (sa + sb) ** 2 / (sa ** 2 / (len(a) - 1) + sb ** 2 / (len(b) - 1))
    half = t_quantile((1 + level) / 2, max(1.0, df)) * math.sqrt(sa + sb)
    return d, d - half, d + half


def excess_sd(successes, episodes) -> float:
    """Run-to-run standard deviation of the success rate beyond evaluation noise: the runs' sample variance less
    the mean unbiased binomial variance ``p (1 - p) / (n - 1)`` of each run's rate, floored at 0."""
    if len(successes) != len(episodes) or len(successes) < 2 or min(episodes) < 2:
        raise ValueError(f"excess_sd: needs two or more runs of 2+ episodes, got {list(successes)} of {list(episodes)}")
    rates = [k / n for k, n in zip(successes, episodes)]
    _, var = _mean_var(rates)
    noise = sum(p * (1 - p) / (n - 1) for p, n in zip(rates, episodes)) / len(rates)
    return math.sqrt(max(0.0, var - noise))


__all__ = ["excess_sd", "mcnemar_exact", "mean_interval", "t_quantile", "welch_interval", "wilson_interval"]
