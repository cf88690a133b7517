"""Chi-square quantiles for whole degrees of freedom, with the standard library alone.

The filter's gates need ``chi2.ppf(p, m)`` for m = 1..12 once per filter; importing scipy.stats
(or scipy.special) for them would cost a replay a fifth of a second of start-up. The survival
function has closed forms for whole m (a Poisson sum for even m, ``erfc`` plus a sum for odd
m), summed from positive terms so that the upper tail, where the gates sit, keeps its relative
precision (a power series serves the lower tail); the quantile solves ``sf(x) = 1 - p`` (or
``cdf(x) = p`` below the median) by safeguarded Newton steps on the log of that tail.
scipy is the test oracle (tests/stream/test_chi2.py).
"""

from __future__ import annotations

import functools
import math


def chi2_sf(x: float, dof: int) -> float:
    """P(X > x) for X ~ chi-square with ``dof`` (a whole number >= 1) degrees of freedom."""
    if dof < 1 or int(dof) != dof:
        raise ValueError(f"degrees of freedom must be a whole number >= 1, got {dof}")
    if x <= 0.0:
        return 1.0
    h = 0.5 * x
    if dof % 2 == 0:  # exp(-h) sum_{i < dof/2} h^i / i!
        term = total = math.exp(-h)
        for i in range(1, dof // 2):
            term *= h / i
            total += term
        return total
    # erfc(sqrt(h)) + sqrt(2 / pi) exp(-h) sum_{r=1}^{(dof-1)/2} x^(r - 1/2) / (1 3 ... (2r - 1))
    total = math.erfc(math.sqrt(h))
    term = math.sqrt(2.0 / math.pi) * math.sqrt(x) * math.exp(-h)
    for r in range(1, (dof - 1) // 2 + 1):
        total += term
        term *= x / (2 * r + 1)
    return total


def chi2_cdf_series(x: float, dof: int) -> float:
    """P(X <= x) by its power series, exp(-h) h^k / Gamma(k + 1) sum_n h^n / ((k + 1)..(k + n))
    with h = x / 2, k = dof / 2: positive terms, precise where the CDF is small."""
    if x <= 0.0:
        return 0.0
    h, k = 0.5 * x, 0.5 * dof
    term = total = 1.0
    n = 1
    while term > 1e-17 * total:
        term *= h / (k + n)
        total += term
        n += 1
    return math.exp(k * math.log(h) - h - math.lgamma(k + 1.0)) * total


def chi2_logpdf(x: float, dof: int) -> float:
    """log of the chi-square density at x > 0."""
    k = 0.5 * dof
    return (k - 1.0) * math.log(x) - 0.5 * x - k * math.log(2.0) - math.lgamma(k)


@functools.lru_cache(maxsize=256)
def chi2_ppf(p: float, dof: int) -> float:
    """The p-quantile of chi-square with ``dof`` whole degrees of freedom, p in (0, 1) (cached:
    a filter asks for the same twelve)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"a probability in (0, 1) is needed, got {p}")
    upper = p >= 0.5  # solve on the tail that is small there: log sf, or log cdf
    target = math.log1p(-p) if upper else math.log(p)

    def tail(x: float) -> float:
        return chi2_sf(x, dof) if upper else chi2_cdf_series(x, dof)

    def gap(x: float) -> float:  # decreasing in x
        t = tail(x)
        return (math.log(t) - target) if upper else (target - math.log(t))

    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while gap(hi) > 0.0:  # bracket the root: gap(lo) > 0 >= gap(hi)
        lo, hi = hi, 2.0 * hi
    x = 0.5 * (lo + hi)
    for _ in range(200):
        f = gap(x)
        if f > 0.0:
            lo = x
        else:
            hi = x
        step = f / math.exp(chi2_logpdf(x, dof) - math.log(tail(x)))  # Newton on log tail
        nxt = x + step
        if not lo < nxt < hi:  # outside the bracket: bisect instead
            nxt = 0.5 * (lo + hi)
        if abs(nxt - x) <= 1e-15 * x or hi - lo <= 1e-15 * hi:
            return nxt
        x = nxt
    return x
