"""Racing against exhaustive evaluation: the same winner, fewer rollouts; exact bounds."""

import numpy as np
import pytest

from erg_jax.batch import stats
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


def test_racing_picks_the_exhaustive_winner_with_fewer_rollouts():
    calls = []

    def evaluate(cands, lo, hi):
        calls.append((tuple(cands), lo, hi))
        return _metrics(cands, lo, hi)

    r = racing.race(len(TRUTH), S, evaluate, "tracking_error_integral", RATES, start=16)
    # exhaustive: every candidate on every scenario, the same rule (certified: every upper bound within its max)
    m = _metrics(range(len(TRUTH)), 0, S)
    certified = [i for i in range(len(TRUTH)) if stats.one_sided(int(m["contact_robot_moving"][i].sum()), S)[1] <= 0.01]
    exhaustive = min(certified, key=lambda i: m["tracking_error_integral"][i].mean())
    assert r.winner == exhaustive == 3
    assert r.rollouts < 0.5 * len(TRUTH) * S, r.rollouts
    assert r.seen[r.winner] == S and r.status[r.winner] == "certified feasible"
    assert r.status[0].startswith("out") and r.status[9] == "out: infeasible"  # the fast but harmful ones
    assert sum(len(c) * (hi - lo) for c, lo, hi in calls) == r.rollouts
    # the winner's bounds are exact on everything it saw
    b = r.bounds[r.winner]["robot_moving"]
    assert b["n"] == S and b["upper95"] == pytest.approx(stats.one_sided(0, S)[1])
    np.testing.assert_allclose(r.objective[r.winner], m["tracking_error_integral"][3].mean(), rtol=1e-12)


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
    assert r.winner not in (None, 3)


@pytest.mark.parametrize("kw,match", [({"start": 1}, "race_start = 1"), ({"hard": S}, "hard = 512")])
def test_bad_racing_settings_are_named(kw, match):
    with pytest.raises(InputError, match=match):
        racing.race(3, S, _metrics, "tracking_error_integral", RATES, **kw)
