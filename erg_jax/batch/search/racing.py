"""Racing: a candidate's evidence grows only while it can still win.

A tuner's candidates are judged on scenarios (people × model error). Racing evaluates all of
them on a few scenarios, then only those still in contention on more, doubling the
scenarios each round, and drops a candidate only on statistical evidence (as in F-Race,
Birattari et al. 2002), so the rollouts go where a decision is made. After each round, with m scenarios seen by a candidate:

- its harm rates are bounded exactly: Clopper–Pearson one-sided 95 % bounds of each
  constrained rate (static violation, robot-moving contact, energy over the limit:
  :func:`erg_jax.batch.stats.one_sided`);
- it is **out, infeasible** where some rate's lower bound already exceeds its allowed
  maximum, or where it harms a scenario that must never be harmed (``hard``: the harmful
  people an adversary found, which a robust search adds; a harm whose maximum is 1, left
  free, does not count there);
- it is **out, worse** where its mean objective's lower 95 % bound (Student t) is above the
  upper bound of another candidate still in the race whose harms are no more frequent (every
  rate's point estimate at most its own) and who has harmed no hard scenario: a candidate is
  never dropped for one that is better only because it takes more risk.

Everything else goes on to the next round, and a candidate put out as worse comes back
(with its evidence so far) where every one that was better fails (is put out itself, or
ends the race uncertified); so a candidate is only ever lost to one that is still in the race
or wins it. (Plain successive halving by the point rates
was tried first and dropped the true winner in tests/batch/search/test_racing.py's problem: at 64
scenarios a candidate whose true harm rate is twice the allowed one looked harm-free and
better.)

A candidate is **certified feasible** once every rate's upper 95 % bound is within its
maximum and it has harmed no hard scenario; a maximum of 0 allows no harm at all (the
candidate is out at its first, and certified by a clean record, whose bound is reported). The winner is the certified-feasible candidate
of smallest mean objective (over the scenarios that are not hard: those only constrain) among those that saw every scenario; where none is certified,
there is no winner, and the survivors say how far they are (the bounds are reported).

A rate bounded at 0.5 % needs ≈ 600 clean scenarios (0 of n: upper bound 1 − 0.05^(1/n)):
the evidence behind a tuned setting is what the pool of scenarios allows, and racing spends
it on the candidates that can still use it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from erg_jax.batch import ranking, stats
from erg_jax.errors import InputError

__all__ = ["Rates", "race", "Race", "RATES", "rates_of"]

#: the constrained rates: name → the per-scenario harm indicator of a metrics dict
RATES = ("static", "robot_moving", "energy")


@dataclasses.dataclass(frozen=True)
class Rates:
    """The largest allowed rate of each harm (fraction of scenarios) and the static limits that
    count (the ``violation_*`` columns)."""

    static: tuple[str, ...]
    max_static: float = 0.0
    max_robot_moving: float = 0.0
    max_energy: float = 0.0
    moving_metric: str = "contact_robot_moving"  # the metric that counts robot-moving contacts (ranking.ROBOT_MOVING)

    def maxima(self) -> dict[str, float]:
        return {"static": self.max_static, "robot_moving": self.max_robot_moving, "energy": self.max_energy}


def rates_of(m: dict, rates: Rates) -> dict[str, np.ndarray]:
    """(P, S) bool per harm: a static violation (or a non-finite rollout), a robot-moving
    contact, an onset over the energy limit."""
    bad = np.asarray(m["nonfinite"], bool).copy()
    for k in rates.static:
        bad |= np.asarray(m[k]) > 0
    return {"static": bad, "robot_moving": np.asarray(m[rates.moving_metric]) > 0,
            "energy": np.asarray(m["contact_energy_ratio_max"]) > 1.0}


@dataclasses.dataclass
class Race:
    """What racing found: per candidate the scenarios it saw, its status, its rates' exact
    bounds and its objective; the winner (index or None); rollouts spent; the rounds."""

    seen: np.ndarray
    status: list[str]
    bounds: list[dict]
    objective: np.ndarray
    objective_ci: list[list[float]]
    winner: int | None
    rollouts: int
    rounds: list[dict]
    metrics: list[dict]


def race(n_candidates: int, scenarios: int, evaluate, objective: str, rates: Rates, *, start: int = 8,
         hard: int = 0, values: dict | None = None) -> Race:
    """Race ``n_candidates`` over ``scenarios`` scenarios (the module docstring).

    ``evaluate(candidates, lo, hi)`` → metrics [len(candidates), hi − lo] of those candidates
    on scenarios lo..hi−1 (one batched call). The first ``hard`` scenarios must never be
    harmed (they are evaluated in the first round) and only constrain: ``objective``, the
    minimised metric (:func:`erg_jax.batch.ranking.per_motion`; ``values`` for a maximised knob),
    is the mean over the other scenarios. Returns a :class:`Race`."""
    if isinstance(start, bool) or not isinstance(start, int) or start < 2:
        raise InputError("race_start", start, "must be an integer >= 2 (scenarios of the first round)")
    if not 0 <= hard < scenarios:
        raise InputError("hard", hard, f"must be in 0..{scenarios - 1} (the scenarios that must never be harmed)")
    maxima = rates.maxima()
    seen = np.zeros(n_candidates, int)
    status = ["in"] * n_candidates
    by = [None] * n_candidates  # the candidates that put one out as worse (it comes back if all of them fail)
    parts = [[] for _ in range(n_candidates)]  # per candidate, the metrics of each scenario block it saw
    rollouts, rounds = 0, []
    target = min(scenarios, hard + start)
    while True:
        alive = [i for i in range(n_candidates) if status[i] == "in"]
        for lo in sorted({int(seen[i]) for i in alive if seen[i] < target}):  # the revived catch up
            group = [i for i in alive if seen[i] == lo]
            m = evaluate(group, lo, target)
            rollouts += len(group) * (target - lo)
            for j, i in enumerate(group):
                parts[i].append({k: np.asarray(v)[j] for k, v in m.items()})
                seen[i] = target
        info = {i: _judge(_merged(parts[i]), objective, rates, maxima, hard, values, i) for i in alive}
        for i in alive:
            if info[i]["infeasible"]:
                status[i] = "out: infeasible"
        contenders = [i for i in alive if status[i] == "in"]
        for i in contenders:  # clearly worse than a candidate whose harms are no more frequent
            better = [j for j in contenders if j != i and status[j] == "in"
                      and info[j]["objective_ci"][1] < info[i]["objective_ci"][0]
                      and all(info[j]["point"][k] <= info[i]["point"][k] for k in RATES) and info[j]["hard_ok"]]
            if better:
                status[i], by[i] = "out: worse", set(better)
        done = target >= scenarios
        if done:
            for i in contenders:
                if status[i] == "in":
                    status[i] = "certified feasible" if info[i]["certified"] else "not certified"
        revived = [i for i in range(n_candidates) if status[i] == "out: worse"
                   and not any(status[j] in ("in", "certified feasible") for j in by[i])]
        for i in revived:  # its better one failed (out, or not certified at the end): it goes on
            status[i], by[i] = "in", None
        rounds.append({"scenarios": target, "evaluated": len(alive),
                       "out_infeasible": [i for i in alive if status[i] == "out: infeasible"],
                       "out_worse": [i for i in alive if status[i] == "out: worse"], "revived": revived})
        if done and not revived:
            break
        if not any(x == "in" for x in status):
            break
        target = min(scenarios, hard + 2 * (target - hard))
    final = {i: _judge(_merged(parts[i]), objective, rates, maxima, hard, values, i)
             for i in range(n_candidates) if parts[i]}
    winners = [i for i in range(n_candidates) if status[i] == "certified feasible" and np.isfinite(final[i]["objective"])]
    winner = min(winners, key=lambda i: final[i]["objective"]) if winners else None
    nan = float("nan")
    return Race(seen=seen, status=status,
                bounds=[final[i]["bounds"] if i in final else {} for i in range(n_candidates)],
                objective=np.asarray([final[i]["objective"] if i in final else nan for i in range(n_candidates)]),
                objective_ci=[final[i]["objective_ci"] if i in final else [nan, nan] for i in range(n_candidates)],
                winner=winner, rollouts=rollouts, rounds=rounds,
                metrics=[_merged(parts[i]) if parts[i] else {} for i in range(n_candidates)])


def _merged(blocks: list[dict]) -> dict:
    if not blocks:
        return {}
    return {k: np.concatenate([np.atleast_1d(b[k]) if b[k].ndim == 0 else b[k] for b in blocks], axis=0)
            for k in blocks[0]}


def _judge(m: dict, objective: str, rates: Rates, maxima: dict, hard: int, values, index: int) -> dict:
    """Bounds, status flags and the objective of one candidate's scenarios so far."""
    m1 = {k: np.asarray(v)[None] for k, v in m.items()}  # one candidate: (1, S)
    harms = {k: v[0] for k, v in rates_of(m1, rates).items()}
    n = harms["static"].shape[0]
    n_random = n - hard
    bounds, infeasible, certified, excess, point = {}, False, True, 0.0, {}
    for k in RATES:
        c = int(harms[k][hard:].sum())
        lower, upper = stats.one_sided(c, n_random)
        bounds[k] = {"count": c, "n": n_random, "lower95": lower, "upper95": upper, "max": maxima[k]}
        if maxima[k] == 0.0:  # none allowed: every scenario must be clean (the bound says what that proves)
            infeasible |= c > 0
        else:
            infeasible |= lower > maxima[k]
            certified &= upper <= maxima[k]
        excess += max(0.0, c / max(n_random, 1) - maxima[k])
        point[k] = c / max(n_random, 1)
    # a hard scenario counts the harms that are constrained (a maximum of 1 leaves a harm free)
    hard_hits = int(sum(harms[k][:hard].sum() for k in RATES if maxima[k] < 1.0)) if hard else 0
    bounds["hard"] = {"scenarios": hard, "harmed": hard_hits}
    infeasible |= hard_hits > 0
    certified &= hard_hits == 0
    vals = None if values is None else {k: np.asarray(v)[index:index + 1] for k, v in values.items()}
    per = ranking.per_motion(m1, objective, vals)[0][hard:]  # the objective is the training people's: hard ones constrain
    obj = float(np.mean(per)) if np.all(np.isfinite(per)) else float("nan")
    ci = stats.mean(per)["ci95"] if np.all(np.isfinite(per)) and per.size > 1 else [obj, obj]
    return {"bounds": bounds, "infeasible": bool(infeasible), "certified": bool(certified), "objective": obj,
            "objective_ci": [float(ci[0]), float(ci[1])], "excess": excess + 10.0 * hard_hits, "point": point,
            "hard_ok": hard_hits == 0}
