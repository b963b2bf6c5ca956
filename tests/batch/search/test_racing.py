"""Racing against exhaustive evaluation: the same winner, fewer rollouts; exact bounds."""

import numpy as np
import pytest
from scipy import stats as sp

from erg_jax.batch.search import racing
from erg_jax.errors import InputError

S = 512
#: candidates: (true mean objective, true robot-moving rate); the best feasible is 3 (1.0, 0)
TRUTH = [(0.6, 0.10), (0.8, 0.04), (1.3, 0.0), (1.0, 0.0), (1.1, 0.0), (1.5, 0.0), (0.9, 0.02), (2.0, 0.0),
         (1.2, 0.0), (1.8, 0.3), (1.6, 0.0), (1.05, 0.0)]


def _metrics(cands, lo, hi):
    """Each candidate's scenarios drawn from (candidate, scenario) alone: the same values whoever asks."""
    out = {"nonfinite": [], "contact_robot_moving": [], "contact_energy_ratio_max": [], "violation_torque": [],
           "tracking_error_integral": [], "contact_count": []}
    for i in cands:
        mu, p = TRUTH[i]
        rows = [np.random.default_rng([i, s]).random(2) for s in range(lo, hi)]
        out["tracking_error_integral"].append([mu + 0.3 * (2 * r[0] - 1) * np.sqrt(3) for r in rows])
        out["contact_robot_moving"].append([int(r[1] < p) for r in rows])
    n = len(cands), hi - lo
    out["nonfinite"] = np.zeros(n, bool)
    out["contact_energy_ratio_max"] = np.zeros(n)
    out["violation_torque"] = np.zeros(n)
    out["contact_count"] = np.asarray(out["contact_robot_moving"])
    return {k: np.asarray(v) for k, v in out.items()}


RATES = racing.Rates(static=("violation_torque",), max_robot_moving=0.01)


def _upper(k, n):
    """The exact one-sided 95 % upper bound of k events in n, from scipy's beta (Clopper–Pearson)."""
    return 1.0 if k == n else float(sp.beta.ppf(0.95, k + 1, n - k))


def _lower(k, n):
    return 0.0 if k == 0 else float(sp.beta.ppf(0.05, k, n - k + 1))


def _exhaustive_winner(m):
    """Every candidate on every scenario, the race's rule written out: certified where the
    robot-moving rate's upper bound is within its maximum, then the smallest mean objective."""
    certified = [i for i in range(len(TRUTH)) if _upper(int(m["contact_robot_moving"][i].sum()), S)
                 <= RATES.max_robot_moving]
    return min(certified, key=lambda i: m["tracking_error_integral"][i].mean())


def test_racing_picks_the_exhaustive_winner_with_fewer_rollouts():
    """The winner of an exhaustive evaluation, for fewer rollouts; every candidate's count, n and
    bounds recomputed from the metrics of the scenarios it saw (counts by hand, scipy's beta).
    Fails on a candidate put out as infeasible by its point rate rather than by its lower bound
    (``c / n > max`` in racing._judge: candidate 0 is out at 1 harm in 32, the winner the same),
    which the winner's clean record alone could not show."""
    calls = []

    def evaluate(cands, lo, hi):
        calls.append((tuple(cands), lo, hi))
        return _metrics(cands, lo, hi)

    r = racing.race(len(TRUTH), S, evaluate, "tracking_error_integral", RATES, start=16)
    # exhaustive: every candidate on every scenario, the same rule (certified: every upper bound within its max)
    m = _metrics(range(len(TRUTH)), 0, S)
    assert r.winner == _exhaustive_winner(m) == 3
    assert r.rollouts < 0.5 * len(TRUTH) * S, r.rollouts
    assert r.seen[r.winner] == S and r.status[r.winner] == "certified feasible"
    assert r.status[0].startswith("out") and r.status[9] == "out: infeasible"  # the fast but harmful ones
    assert sum(len(c) * (hi - lo) for c, lo, hi in calls) == r.rollouts
    # every candidate's bounds are exact on the scenarios it saw (its first seen[i]), harmed or not
    harmed_some = 0
    for i in range(len(TRUTH)):
        n = int(r.seen[i])
        assert n >= 16 and r.status[i] != "in", (i, n, r.status[i])
        k = int(m["contact_robot_moving"][i, :n].sum())
        harmed_some += k > 0
        b = r.bounds[i]["robot_moving"]
        assert (b["count"], b["n"]) == (k, n), (i, b)
        assert b["upper95"] == pytest.approx(_upper(k, n), abs=1e-12) and b["lower95"] == pytest.approx(
            _lower(k, n), abs=1e-12), (i, b)
        for name in ("static", "energy"):  # never harmed here: 0 of n
            assert r.bounds[i][name]["count"] == 0 and r.bounds[i][name]["upper95"] == pytest.approx(_upper(0, n))
        np.testing.assert_allclose(r.objective[i], m["tracking_error_integral"][i, :n].mean(), rtol=1e-12)
        if r.status[i] == "out: infeasible":  # put out on evidence: its lower bound above the maximum
            assert _lower(k, n) > RATES.max_robot_moving, (i, k, n)
    assert harmed_some >= 3, "the bounds must be checked where the counts are not 0"
    assert r.seen[r.winner] == S and r.bounds[r.winner]["robot_moving"]["upper95"] == pytest.approx(1 - 0.05 ** (1 / S))


def test_without_enough_scenarios_nothing_is_certified():
    r = racing.race(len(TRUTH), 64, _metrics, "tracking_error_integral", RATES, start=16)
    assert r.winner is None and "certified feasible" not in r.status  # 0/64 bounds the rate by 4.6 %, not 1 %
    assert any(s == "not certified" for s in r.status)


def test_hard_scenarios_must_never_be_harmed():
    def evaluate(cands, lo, hi):
        m = _metrics(cands, lo, hi)
        if lo == 0:  # scenario 0 (hard) harms candidate 3, the otherwise best
            m["contact_robot_moving"][list(cands).index(3), 0] = 1 if 3 in cands else 0
        return m

    r = racing.race(len(TRUTH), S, evaluate, "tracking_error_integral", RATES, start=16, hard=1)
    assert r.status[3] == "out: infeasible" and r.bounds[3]["hard"]["harmed"] == 1
    # the rest as exhaustive evaluation ranks them: the hard scenario is no random one (the bounds count the
    # others), so every candidate but 3 is judged on scenarios 1..S-1
    m = evaluate(range(len(TRUTH)), 0, S)
    rest = {k: v[:, 1:] for k, v in m.items()}
    certified = [i for i in range(len(TRUTH)) if i != 3
                 and _upper(int(rest["contact_robot_moving"][i].sum()), S - 1) <= RATES.max_robot_moving]
    assert r.winner == min(certified, key=lambda i: rest["tracking_error_integral"][i].mean())
    w = r.bounds[r.winner]["robot_moving"]
    assert w["n"] == S - 1 and r.bounds[r.winner]["hard"] == {"scenarios": 1, "harmed": 0}


@pytest.mark.parametrize("kw,match", [({"start": 1}, "race_start = 1"), ({"hard": S}, "hard = 512")])
def test_bad_racing_settings_are_named(kw, match):
    with pytest.raises(InputError, match=match):
        racing.race(3, S, _metrics, "tracking_error_integral", RATES, **kw)
