"""Confidence intervals against scipy computed independently, and hand cases."""

import math

import numpy as np
import pytest
from scipy import stats as sp

from erg_jax.batch import stats


@pytest.mark.parametrize("k,n", [(0, 32), (1, 32), (16, 32), (31, 32), (32, 32), (3, 10), (250, 1000)])
def test_rate_is_the_exact_clopper_pearson_interval(k, n):
    r = stats.rate(k, n)
    lo, hi = r["ci95"]
    # independent reference: the beta quantiles of Clopper & Pearson (1934)
    want_lo = 0.0 if k == 0 else sp.beta.ppf(0.025, k, n - k + 1)
    want_hi = 1.0 if k == n else sp.beta.ppf(0.975, k + 1, n - k)
    assert lo == pytest.approx(want_lo, abs=1e-10) and hi == pytest.approx(want_hi, abs=1e-10)
    # and its definition: at each end the binomial tail beyond k is exactly 2.5 %
    if k < n:
        assert sp.binom.cdf(k, n, hi) == pytest.approx(0.025, abs=1e-9)
    if k > 0:
        assert sp.binom.sf(k - 1, n, lo) == pytest.approx(0.025, abs=1e-9)
    assert r["count"] == k and r["n"] == n and r["rate"] == k / n and lo <= k / n <= hi


@pytest.mark.parametrize("k,n", [(0, 1), (0, 32), (1, 32), (5, 32), (31, 32), (32, 32), (3, 600), (250, 1000)])
def test_one_sided_bounds_are_the_exact_clopper_pearson_bounds(k, n):
    """The one-sided 95 % bounds the racing tuner certifies with, against their definition: the
    upper bound is the rate at which seeing k or fewer events has probability 5 % (binomial CDF),
    the lower the one at which k or more has 5 % (and the beta quantiles of Clopper & Pearson);
    0 and n events by hand. Fails on the two-sided level in a one-sided bound (the 97.5 % quantile:
    0/32 would bound the rate by 0.109, not 0.089) and on beta shapes swapped between the ends."""
    lo, hi = stats.one_sided(k, n)
    if k < n:
        assert sp.binom.cdf(k, n, hi) == pytest.approx(0.05, abs=1e-9)
        assert hi == pytest.approx(sp.beta.ppf(0.95, k + 1, n - k), abs=1e-10)
    else:
        assert hi == 1.0
    if k > 0:
        assert sp.binom.sf(k - 1, n, lo) == pytest.approx(0.05, abs=1e-9)
        assert lo == pytest.approx(sp.beta.ppf(0.05, k, n - k + 1), abs=1e-10)
    else:
        assert lo == 0.0 and hi == pytest.approx(1.0 - 0.05 ** (1.0 / n), rel=1e-12)  # the rule of three's exact form
    assert lo <= k / n <= hi
    # one-sided at 95 % is tighter than the two-sided 95 % interval's end (its 97.5 % quantile)
    two = stats.rate(k, n)["ci95"]
    assert two[0] <= lo and hi <= two[1]
    with pytest.raises(ValueError, match=f"k = {n + 1}, n = {n}"):
        stats.one_sided(n + 1, n)


def test_zero_of_32_by_hand():
    r = stats.rate(0, 32)
    # two-sided upper end: 1 - 0.025^(1/32); one-sided 95 % bound 1 - 0.05^(1/32) ≈ 3/n
    assert r["ci95"] == [0.0, pytest.approx(0.1089, abs=1e-4)]
    assert r["upper95_one_sided"] == pytest.approx(1 - 0.05 ** (1 / 32), rel=1e-12)
    assert abs(r["upper95_one_sided"] - 3 / 32) < 0.01
    assert stats.format_rate(r) == "0/32 [0.00, 0.11], ≤ 0.09"
    # a rare rate keeps two significant digits of its upper end (the H100's 2/2048 printed [0.00, 0.00])
    lo, hi = sp.beta.ppf(0.025, 2, 2047), sp.beta.ppf(0.975, 3, 2046)
    assert stats.format_rate(stats.rate(2, 2048)) == f"2/2048 [{lo:.4f}, {hi:.4f}]" == "2/2048 [0.0001, 0.0035]"
    assert stats.format_rate(stats.rate(0, 2048)) == "0/2048 [0.0000, 0.0018], ≤ 0.0015"
    assert stats.format_rate(stats.rate(0, 10 ** 6)) == "0/1000000 [0.0000000, 0.0000037], ≤ 0.0000030"
    assert "upper95_one_sided" not in stats.rate(1, 32)
    with pytest.raises(ValueError, match="k = 3, n = 2"):
        stats.rate(3, 2)


def test_mean_is_the_student_t_interval():
    x = np.arange(1.0, 11.0)  # mean 5.5, s = 3.0277
    m = stats.mean(x)
    lo, hi = sp.t.interval(0.95, 9, loc=x.mean(), scale=sp.sem(x))
    assert m["mean"] == 5.5 and m["n"] == 10 and m["excluded"] == 0
    np.testing.assert_allclose(m["ci95"], [lo, hi], rtol=1e-12)
    # by hand: t(0.975, 9) = 2.262157 (tables)
    np.testing.assert_allclose(m["ci95"], [5.5 - 2.262157 * 3.0276504 / math.sqrt(10),
                                           5.5 + 2.262157 * 3.0276504 / math.sqrt(10)], rtol=1e-6)


def test_a_z_interval_at_n_32_is_four_percent_too_narrow():
    x = np.random.default_rng(0).normal(size=32)
    m = stats.mean(x)
    half = (m["ci95"][1] - m["ci95"][0]) / 2
    z_half = 1.959963984540054 * x.std(ddof=1) / math.sqrt(32)
    assert half / z_half == pytest.approx(sp.t.ppf(0.975, 31) / 1.959963984540054, rel=1e-12)
    assert 1.035 < half / z_half < 1.045


def test_mean_says_what_it_left_out():
    m = stats.mean([1.0, np.nan, 3.0, np.inf])
    assert m["mean"] == 2.0 and m["n"] == 2 and m["excluded"] == 2
    assert stats.format_mean(m) == f"2.000 [{m['ci95'][0]:.3f}, {m['ci95'][1]:.3f}] (n = 2, 2 not finite)"
    one = stats.mean([4.0])
    assert one["ci95"] == [None, None] and one["n"] == 1
    assert stats.mean([2.0, 2.0, 2.0])["ci95"] == [2.0, 2.0]
    none = stats.mean([np.nan])
    assert none["mean"] is None and none["excluded"] == 1 and stats.format_mean(none) == "— (n = 0, 1 not finite)"
