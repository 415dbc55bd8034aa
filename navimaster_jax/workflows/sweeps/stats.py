"""Paired differences with a 95 % CI and the minimum detectable effect (MDE): the arithmetic of the claims.

Pure Python (math only; the package does not depend on scipy). The Student-t quantile is found by bisection
on the t CDF, F(t) = 1 − ½·I_{ν/(ν+t²)}(ν/2, ½) for t ≥ 0, with the regularised incomplete beta I_x(a, b)
evaluated by its continued fraction (modified Lentz). tests/test_sweep_stats.py checks it against tables.

For paired differences d_1..d_n (the same seed, or the same held-out sample, under two variants):

  mean d̄, sd s (ddof 1), se = s/√n, df = n − 1
  95 % CI   d̄ ± t_{1−α/2, df}·se                     (α = 0.05)
  MDE       (t_{1−α/2, df} + t_{power, df})·se       (power = 0.8, two-sided α; the usual central-t
                                                      approximation to the noncentral-t power of a paired
                                                      t-test; df = None gives the normal approximation
                                                      z_{0.975} + z_{0.8} = 2.80)

With n = 1 there is no spread: estimate() returns the difference with NaN CI and MDE.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

ALPHA = 0.05
POWER = 0.8

__all__ = [
    "ALPHA",
    "POWER",
    "PairedEstimate",
    "detectable_effect",
    "estimate",
    "n_needed",
    "normal_quantile",
    "paired",
    "seeds_needed",
    "t_cdf",
    "t_quantile",
    "verdict",
]


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (Numerical Recipes §6.4, modified Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        for num in (
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            return h
    raise ArithmeticError(f"incomplete beta: no convergence for a={a}, b={b}, x={x}")


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b), 0 ≤ x ≤ 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):  # the fraction converges fast here; else use the symmetry
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float | None) -> float:
    """P(T ≤ t) for Student's t with df degrees of freedom (df None: the standard normal)."""
    if df is None:
        return 0.5 * math.erfc(-t / math.sqrt(2.0))
    if df <= 0:
        raise ValueError(f"df must be > 0, got {df}")
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))  # P(T > |t|)
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float | None) -> float:
    """The p-quantile of Student's t (df None: the standard normal), by bisection on t_cdf to ~1e-12."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    if p == 0.5:
        return 0.0
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def normal_quantile(p: float) -> float:
    """The p-quantile of the standard normal."""
    return t_quantile(p, None)


def detectable_effect(se: float, df: float | None, alpha: float = ALPHA, power: float = POWER) -> float:
    """MDE = (t_{1−α/2, df} + t_{power, df})·se: the true difference a two-sided level-α test detects with
    the given power (df None: normal quantiles)."""
    return (t_quantile(1.0 - alpha / 2.0, df) + t_quantile(power, df)) * se


class PairedEstimate(NamedTuple):
    """A paired difference: mean, sd (ddof 1), se, n pairs, df = n − 1, the CI and the MDE (NaN if n < 2)."""

    mean: float
    sd: float
    se: float
    n: int
    df: int
    ci_low: float
    ci_high: float
    mde: float


def estimate(diffs: Sequence[float], alpha: float = ALPHA, power: float = POWER) -> PairedEstimate:
    """The t-interval (n − 1 dof) and MDE of paired differences; n = 1 gives NaN sd, se, CI and MDE.

    Raises:
      ValueError: no differences.
    """
    n = len(diffs)
    if n == 0:
        raise ValueError("no paired differences")
    mean = sum(diffs) / n
    if n < 2:
        nan = float("nan")
        return PairedEstimate(mean, nan, nan, 1, 0, nan, nan, nan)
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
    se = sd / math.sqrt(n)
    half = t_quantile(1.0 - alpha / 2.0, n - 1) * se
    return PairedEstimate(
        mean, sd, se, n, n - 1, mean - half, mean + half, detectable_effect(se, n - 1, alpha, power)
    )


def paired(a: Mapping, b: Mapping) -> tuple[list[float], list]:
    """(a[k] − b[k] for the keys both have, in sorted key order; those keys): seeds or held-out samples."""
    keys = sorted(set(a) & set(b))
    return [float(a[k]) - float(b[k]) for k in keys], keys


def n_needed(
    sd: float, target_mde: float, alpha: float = ALPHA, power: float = POWER, n_max: int = 10**7
) -> int:
    """The fewest pairs n ≥ 2 with (t_{1−α/2, n−1} + t_{power, n−1})·sd/√n ≤ target_mde (seeds or samples).

    Raises:
      ValueError: sd < 0, target ≤ 0, or n_max pairs are not enough.
    """
    if sd < 0 or not target_mde > 0:
        raise ValueError(f"need sd ≥ 0 and target_mde > 0, got sd={sd}, target_mde={target_mde}")

    def ok(n: int) -> bool:
        return detectable_effect(sd / math.sqrt(n), n - 1, alpha, power) <= target_mde

    if not ok(n_max):
        raise ValueError(f"sd={sd}: more than {n_max} pairs needed for MDE {target_mde}")
    lo, hi = 1, n_max  # ok(lo) false by convention (n = 1 has no spread), ok(hi) true; the MDE falls in n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def seeds_needed(
    seed_sd: float,
    target_mde: float,
    sample_sd: float | None = None,
    n_samples: int | None = None,
    new_samples: int | None = None,
    alpha: float = ALPHA,
    power: float = POWER,
) -> int:
    """Seeds for a target MDE from a pilot's per-seed paired sd, optionally for another held-out size.

    The per-seed paired difference is taken as a between-seed part plus the sample noise of its mean:
    seed_sd² = σ_b² + sample_sd²/n_samples (sample noise independent across seeds). With sample_sd,
    n_samples and new_samples given, the sd at new_samples is √(max(σ_b², 0) + sample_sd²/new_samples).

    Args:
      seed_sd: sd (ddof 1) over seeds of the pilot's paired differences.
      target_mde: the MDE wanted.
      sample_sd: sd over held-out samples of the per-sample paired differences (pilot).
      n_samples: held-out samples behind seed_sd.
      new_samples: the planned held-out size.

    Returns:
      The number of seeds (n_needed of the adjusted sd).
    """
    sd = seed_sd
    if sample_sd is not None and n_samples and new_samples:
        between = max(seed_sd**2 - sample_sd**2 / n_samples, 0.0)
        sd = math.sqrt(between + sample_sd**2 / new_samples)
    return n_needed(sd, target_mde, alpha, power)


def verdict(est: PairedEstimate, required_mde: float | None) -> str:
    """The claim's verdict from a paired estimate in the claimed direction (positive = as claimed).

    supported / contradicted: the CI excludes 0 on the claimed / opposite side; otherwise "no effect
    detected (MDE=…)" when the MDE reaches required_mde, "underpowered (MDE=…)" when it does not, and
    "inconclusive (MDE=…, no required MDE)" for a metric without one; "not judged" without a CI.
    """
    if math.isnan(est.ci_low):
        return "not judged (1 seed, no per-sample results)"
    if est.ci_low > 0:
        return "supported"
    if est.ci_high < 0:
        return "contradicted"
    if required_mde is None:
        return f"inconclusive (MDE={est.mde:.3g}, no required MDE)"
    if est.mde <= required_mde:
        return f"no effect detected (MDE={est.mde:.3g})"
    return f"underpowered (MDE={est.mde:.3g})"
