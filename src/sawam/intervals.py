"""Confidence intervals of success rates (torch-free: the LIBERO harness uses it too).

Two kinds of interval. Over evaluation episodes of one policy: :func:`wilson_interval` (a binomial rate) and
:func:`mcnemar_exact` (two policies on the same episodes). Over training runs of one recipe:
:func:`mean_interval` (Student t over the runs' success rates), :func:`welch_interval` (the difference of two
recipes' means) and :func:`excess_sd` (the run-to-run spread left after the episodes' binomial noise), with the
p-values of the same tests (:func:`paired_t_p`, :func:`welch_p`). Across a family of tests: :func:`holm`. The first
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


def _t_central_mass(t: float, df: float, n: int = 1000) -> float:
    """``P(0 < T < t)`` for Student's t with ``df`` degrees of freedom, ``t >= 0``: with ``t = sqrt(df) tan(theta)``
    the density becomes ``c cos(theta)^(df-1)`` on ``[0, pi/2)``, ``c = Gamma((df+1)/2) / (sqrt(pi) Gamma(df/2))``:
    bounded and smooth, so Simpson's rule (``n`` even) integrates it to ~1e-10."""
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(math.pi)
    theta = math.atan(t / math.sqrt(df))
    h = theta / n
    f = [math.cos(i * h) ** (df - 1) for i in range(n + 1)]
    return c * h / 3 * (f[0] + f[-1] + 4 * sum(f[1:-1:2]) + 2 * sum(f[2:-1:2]))


def t_quantile(q: float, df: float) -> float:
    """Quantile ``q`` (0.5 < q < 1) of Student's t with ``df`` >= 1 degrees of freedom: bisection on
    ``theta = atan(t / sqrt(df))`` inverts ``P(0 < T < t) = q - 1/2`` (:func:`_t_central_mass`)."""
    if not 0.5 < q < 1 or not df >= 1:
        raise ValueError(f"t_quantile: expected 0.5 < q < 1 and df >= 1, got q={q}, df={df}")
    lo, hi = 0.0, math.pi / 2
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _t_central_mass(math.sqrt(df) * math.tan(mid), df) < q - 0.5 else (lo, mid)
    return math.sqrt(df) * math.tan((lo + hi) / 2)


def t_p_value(t: float, df: float) -> float:
    """Two-sided p-value ``P(|T| >= |t|)`` of Student's t with ``df`` >= 1 degrees of freedom."""
    if not df >= 1 or not math.isfinite(t):
        raise ValueError(f"t_p_value: expected a finite t and df >= 1, got t={t}, df={df}")
    return min(1.0, max(0.0, 1.0 - 2.0 * _t_central_mass(abs(t), df)))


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


def paired_t_p(a, b) -> float:
    """Two-sided p-value of the paired t test of ``mean(a - b) = 0`` (``a[i]``, ``b[i]`` matched; 2+ pairs; the
    test of :func:`sawam.analysis.runs.paired_run_difference`'s interval). 0 differences everywhere give 1."""
    if len(a) != len(b) or len(a) < 2:
        raise ValueError(f"paired_t_p: needs two or more matched pairs, got {len(a)} and {len(b)} values")
    m, var = _mean_var([x - y for x, y in zip(a, b)])
    if var == 0:
        return 1.0 if m == 0 else 0.0
    return t_p_value(m / math.sqrt(var / len(a)), len(a) - 1)


def welch_p(a, b) -> float:
    """Two-sided p-value of Welch's t test of ``mean(a) = mean(b)`` (the test of :func:`welch_interval`)."""
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"welch_p: needs two or more runs per group, got {len(a)} and {len(b)}")
    (ma, va), (mb, vb) = _mean_var(a), _mean_var(b)
    sa, sb = va / len(a), vb / len(b)
    if sa + sb == 0:
        return 1.0 if ma == mb else 0.0
    df = (sa + sb) ** 2 / (sa ** 2 / (len(a) - 1) + sb ** 2 / (len(b) - 1))
    return t_p_value((ma - mb) / math.sqrt(sa + sb), max(1.0, df))


def holm(pvalues) -> list[float]:
    """Holm's step-down adjustment of ``m`` p-values for the family-wise error rate: sorted ascending,
    ``p_(i)`` becomes ``max_{j <= i} min(1, (m - j + 1) p_(j))``; returned in the input's order. A test is
    rejected at level ``alpha`` when its adjusted p-value is <= ``alpha``."""
    ps = [float(p) for p in pvalues]
    if any(not (0.0 <= p <= 1.0) for p in ps):
        raise ValueError(f"holm: p-values must lie in [0, 1], got {ps}")
    m, out, running = len(ps), [0.0] * len(ps), 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda k: ps[k])):
        running = max(running, min(1.0, (m - rank) * ps[i]))
        out[i] = running
    return out


def excess_sd(successes, episodes) -> float:
    """Run-to-run standard deviation of the success rate beyond evaluation noise: the runs' sample variance less
    the mean unbiased binomial variance ``p (1 - p) / (n - 1)`` of each run's rate, floored at 0."""
    if len(successes) != len(episodes) or len(successes) < 2 or min(episodes) < 2:
        raise ValueError(f"excess_sd: needs two or more runs of 2+ episodes, got {list(successes)} of {list(episodes)}")
    rates = [k / n for k, n in zip(successes, episodes)]
    _, var = _mean_var(rates)
    noise = sum(p * (1 - p) / (n - 1) for p, n in zip(rates, episodes)) / len(rates)
    return math.sqrt(max(0.0, var - noise))


__all__ = ["excess_sd", "holm", "mcnemar_exact", "mean_interval", "paired_t_p", "t_p_value", "t_quantile",
           "welch_interval", "welch_p", "wilson_interval"]
