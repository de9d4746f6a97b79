"""Statistics over the seeds of one experiment row: mean, sample std, 95 % t-interval, and the
seeds a paired comparison needs (power and interval width)."""
from __future__ import annotations

import math
import statistics
from collections.abc import Iterable

# Student's t at 97.5 % by degrees of freedom (n − 1), as published (3 decimals); beyond the
# table, the exact quantile (t_quantile_975), never the normal 1.96 (df 10: 2.228, df 20: 2.086).
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
Z975, Z80 = statistics.NormalDist().inv_cdf(0.975), statistics.NormalDist().inv_cdf(0.80)


def t_two_sided_coverage(t: float, df: int) -> float:
    """P(|T| ≤ t) for Student's t with integer ``df`` ≥ 1 (the closed forms of Abramowitz &
    Stegun 26.7.3–4 in θ = atan(t/√df))."""
    theta = math.atan(t / math.sqrt(df))
    c2, s = math.cos(theta) ** 2, math.sin(theta)
    if df % 2:           # odd: (2/π)(θ + sinθ·cosθ·(1 + 2/3 cos² + 2·4/(3·5) cos⁴ + …))
        total, term = 0.0, math.cos(theta)
        for k in range(1, df - 1, 2):
            total += term
            term *= c2 * (k + 1) / (k + 2)
        return 2 / math.pi * (theta + s * total) if df > 1 else 2 * theta / math.pi
    total, term = 0.0, 1.0   # even: sinθ·(1 + 1/2 cos² + 1·3/(2·4) cos⁴ + …)
    for k in range(1, df, 2):
        total += term
        term *= c2 * k / (k + 1)
    return s * total


def t_quantile_975(df: int) -> float:
    """t₀.₉₇₅ with ``df`` degrees of freedom (the 95 % two-sided quantile), by bisection."""
    lo, hi = 0.0, 1000.0
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if t_two_sided_coverage(mid, df) < 0.95 else (lo, mid)
    return (lo + hi) / 2


def t95(df: int) -> float:
    """The 95 % two-sided t quantile the reports use: the published table, then exact."""
    return T95[df] if df in T95 else t_quantile_975(df)


def pairs_for_power(sd: float, effect: float) -> int:
    """Pairs a paired t-test needs to detect ``effect`` (two-sided α = 0.05, power 0.8):
    (z₀.₉₇₅ + z₀.₈)² σ²/δ² + z₀.₉₇₅²/2 rounded up (Guenther's correction of the normal formula,
    within one pair of the exact noncentral-t answer for n ≥ 3)."""
    return max(2, math.ceil(((Z975 + Z80) * sd / effect) ** 2 + Z975 ** 2 / 2))


def pairs_for_interval(sd: float, half_width: float) -> int:
    """The smallest n ≥ 2 whose 95 % t-interval of a paired mean is at most ±``half_width``."""
    n = 2
    while t_quantile_975(n - 1) * sd / math.sqrt(n) > half_width and n < 10_000:
        n += 1
    return n


def mean_std(values: Iterable[float]) -> tuple[float, float | None]:
    """Mean and sample std (ddof = 1) of at least one value; std None for one value."""
    values = list(values)
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else None


def mean_ci(values: Iterable[float]) -> tuple[float, float | None]:
    """Mean and the half-width of its 95 % t-interval (sample std, ddof = 1); None for n < 2."""
    values = list(values)
    mean, sd = mean_std(values)
    if sd is None:
        return mean, None
    return mean, t95(len(values) - 1) * sd / math.sqrt(len(values))
