"""The sweep summary's per-set statistics against a reference written out: each set's rows picked by a
boolean mask, its rates from scipy's binomtest and its means from scipy's t interval, on a table whose rows
are shuffled (a set's rows need not be contiguous) and whose values repeat (the same (k, n) and df asked for
many times, which the statistics cache)."""

import numpy as np
from scipy import stats as sp

from erg_jax.batch.results import report


def _table(rng, sets=40, people=9):
    n = sets * people
    cols = {"param_set": np.repeat(np.arange(sets), people), "scenario": np.tile(np.arange(people), sets)}
    cols["contact_count"] = rng.integers(0, 2, n) * rng.integers(1, 4, n)
    cols["contact_robot_moving"] = rng.integers(0, 2, n) * (rng.random(n) < 0.3)
    cols["contact_energy_ratio_max"] = rng.choice([0.0, 0.5, 1.0, 1.5], n)
    cols["nonfinite"] = rng.random(n) < 0.05
    cols["time_to_target_unsettled"] = rng.integers(0, 2, n) * (rng.random(n) < 0.2)
    for k in report.STATIC:
        cols[k] = np.where(rng.random(n) < 0.1, rng.random(n), 0.0)
    for k in report.PERFORMANCE:
        cols[k] = rng.normal(1.0, 0.3, n)
    cols["time_to_target_mean"][rng.random(n) < 0.1] = np.nan
    cols["final_error"][cols["param_set"] == 3] = 0.25  # every value of a set equal: a zero-width interval
    shuffle = rng.permutation(n)
    vals = {"erg.kappa_s": rng.uniform(30.0, 600.0, sets)}
    cols = {k: v[shuffle] for k, v in cols.items()}
    cols["erg.kappa_s"] = vals["erg.kappa_s"][cols["param_set"]]
    return cols, vals


def _rate(events):
    k, n = int(events.sum()), events.size
    ci = sp.binomtest(k, n).proportion_ci(0.95, method="exact")
    return k, n, [float(ci.low), float(ci.high)]


def _mean(x):
    fin = x[np.isfinite(x)]
    m = float(fin.mean())
    sem = float(fin.std(ddof=1)) / np.sqrt(fin.size)
    lo, hi = (m, m) if sem == 0.0 else sp.t.interval(0.95, fin.size - 1, loc=m, scale=sem)
    return m, [float(lo), float(hi)], int(fin.size), int(x.size - fin.size)


def test_every_sets_rates_and_means_equal_scipy_on_its_own_rows():
    """Fails on a set's rows taken as a contiguous block of the unsorted table, on an interval of
    another (k, n) returned by the cache, and on the t quantile of another df."""
    cols, vals = _table(np.random.default_rng(7))
    got = report.summarize(cols, vals)
    assert [row["param_set"] for row in got] == list(range(40))
    for p, row in enumerate(got):
        sel = cols["param_set"] == p
        static = np.any([cols[k][sel] > 0 for k in report.STATIC], axis=0)
        events = {"static_violation": static, "contact": cols["contact_count"][sel] > 0,
                  "robot_moving_contact": cols["contact_robot_moving"][sel] > 0,
                  "energy_over_limit": cols["contact_energy_ratio_max"][sel] > 1.0,
                  "nonfinite": cols["nonfinite"][sel], "never_settled": cols["time_to_target_unsettled"][sel] > 0}
        assert set(row["rates"]) == set(events), row["rates"].keys()
        for name, e in events.items():
            k, n, ci = _rate(e)
            r = row["rates"][name]
            assert (r["count"], r["n"], r["ci95"]) == (k, n, ci), (p, name)
        for k in report.PERFORMANCE:
            m, ci, n, excluded = _mean(cols[k][sel])
            got_m = row["means"][k]
            assert (got_m["mean"], got_m["ci95"], got_m["n"], got_m["excluded"]) == (m, ci, n, excluded), (p, k)
        assert row["violations_by_kind"] == {k: int((cols[k][sel] > 0).sum()) for k in report.STATIC}
        assert row["parameters"] == {"erg.kappa_s": float(vals["erg.kappa_s"][p])} and row["rollouts"] == 9
    assert got[3]["means"]["final_error"]["ci95"] == [0.25, 0.25]
