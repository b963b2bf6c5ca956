"""Confidence intervals of what a batch measured: rates and means, with n always said.

Rates (``k`` events in ``n`` rollouts) get the exact Clopper–Pearson 95 %
interval (``scipy.stats.binomtest(k, n).proportion_ci(0.95, method="exact")``):
it never covers less than 95 %, also at small n and at 0 or n events, where a
normal approximation is too narrow. Zero events in n also state the one-sided
95 % upper bound, 1 − 0.05^(1/n) (≈ 3/n, the "rule of three"): 0 of 32 bounds
the rate by 0.089 one-sided, by 0.109 as the top of the two-sided interval.

Means get the Student-t 95 % interval, mean ± t(0.975, n − 1) · s / √n
(``scipy.stats.t.interval``), over the finite values; the count of values
left out (NaN: e.g. a rollout that never settled) is returned beside n, never
dropped silently.
"""

from __future__ import annotations

import functools
import math

import numpy as np

__all__ = ["LEVEL", "RATE_METHOD", "MEAN_METHOD", "rate", "rate_of", "one_sided", "mean", "format_rate", "format_mean"]

LEVEL = 0.95
RATE_METHOD = "Clopper–Pearson exact 95 %"
MEAN_METHOD = "Student-t 95 %"


@functools.lru_cache(maxsize=65536)
def _clopper_pearson(k: int, n: int) -> tuple[float, float]:
    """scipy's exact interval of k in n, once per (k, n): a sweep's thousands of parameter sets over
    the same people ask for the same few pairs, and each costs a root search."""
    from scipy import stats

    ci = stats.binomtest(k, n).proportion_ci(LEVEL, method="exact")
    return float(ci.low), float(ci.high)


@functools.lru_cache(maxsize=65536)
def _t_quantiles(df: int) -> tuple[float, float]:
    """The standard Student-t quantiles of the two-sided LEVEL interval with ``df`` degrees of
    freedom, as ``scipy.stats.t.interval`` computes them (its interval is loc + scale · these)."""
    from scipy import stats

    return float(stats.t.ppf((1.0 - LEVEL) / 2, df)), float(stats.t.ppf((1.0 + LEVEL) / 2, df))


def rate(k: int, n: int) -> dict:
    """``{count, n, rate, ci95: [lo, hi], method}`` of ``k`` events in ``n`` trials; for
    k = 0 also ``upper95_one_sided``."""
    k, n = int(k), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"rate: need 0 <= k <= n and n >= 1, got k = {k}, n = {n}")
    out = {"count": k, "n": n, "rate": k / n, "ci95": list(_clopper_pearson(k, n)), "method": RATE_METHOD}
    if k == 0:
        out["upper95_one_sided"] = 1.0 - (1.0 - LEVEL) ** (1.0 / n)
    return out


def one_sided(k: int, n: int) -> tuple[float, float]:
    """The exact (Clopper–Pearson) one-sided 95 % bounds of a rate, ``k`` events in ``n`` trials:
    (lower: the rate is above it with 95 % confidence, 0 for k = 0; upper: below it with 95 %,
    1 − 0.05^(1/n) for k = 0, 1 for k = n)."""
    from scipy import stats

    k, n = int(k), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"one_sided: need 0 <= k <= n and n >= 1, got k = {k}, n = {n}")
    lower = 0.0 if k == 0 else float(stats.beta.ppf(1.0 - LEVEL, k, n - k + 1))
    upper = 1.0 if k == n else float(stats.beta.ppf(LEVEL, k + 1, n - k))
    return lower, upper


def rate_of(events) -> dict:
    """:func:`rate` of a boolean array (one entry per trial)."""
    e = np.asarray(events, bool).ravel()
    return rate(int(e.sum()), e.size)


def mean(x) -> dict:
    """``{mean, ci95: [lo, hi], n, excluded, method}`` over the finite values of ``x``;
    ``excluded`` counts the non-finite ones; the interval is None below n = 2."""
    x = np.asarray(x, np.float64).ravel()
    fin = x[np.isfinite(x)]
    out = {"mean": None, "ci95": [None, None], "n": int(fin.size), "excluded": int(x.size - fin.size),
           "method": MEAN_METHOD}
    if fin.size == 0:
        return out
    m = float(fin.mean())
    out["mean"] = m
    if fin.size >= 2:
        sem = float(fin.std(ddof=1)) / math.sqrt(fin.size)
        # every value equal: a zero-width interval (scipy returns NaN for scale 0)
        if sem == 0.0:
            lo, hi = m, m
        else:
            q_lo, q_hi = _t_quantiles(fin.size - 1)
            lo, hi = q_lo * sem + m, q_hi * sem + m
        out["ci95"] = [float(lo), float(hi)]
    return out


def format_rate(r: dict, digits: int = 2) -> str:
    """``"3/32 [0.02, 0.25]"``; zero events add the one-sided bound: ``"0/32 [0.00, 0.11], ≤ 0.09"``.
    An interval whose upper end would print as 0 at ``digits`` decimals gets the decimals that show
    it to two significant digits: ``"2/2048 [0.0001, 0.0035]"``, not ``"[0.00, 0.00]"``."""
    lo, hi = r["ci95"]
    if 0.0 < hi < 10.0 ** -digits:
        digits = 1 - math.floor(math.log10(hi))
    s = f"{r['count']}/{r['n']} [{lo:.{digits}f}, {hi:.{digits}f}]"
    if r["count"] == 0 and "upper95_one_sided" in r:
        s += f", ≤ {r['upper95_one_sided']:.{digits}f}"
    return s


def format_mean(m: dict, digits: int = 3) -> str:
    """``"1.234 [1.100, 1.368] (n = 30)"``, ``"—"`` without a finite value; excluded values are said."""
    if m["mean"] is None:
        s = "—"
    else:
        lo, hi = m["ci95"]
        s = f"{m['mean']:.{digits}f}" + ("" if lo is None else f" [{lo:.{digits}f}, {hi:.{digits}f}]")
    s += f" (n = {m['n']}" + (f", {m['excluded']} not finite" if m.get("excluded") else "") + ")"
    return s
