"""The eight steps of ``erg-jax guide``: one :class:`Step` per guideline of the paper (Sec. 5.2), in :data:`STEPS`.

Each step is a measurement that fixes its knobs before the next one starts (a :class:`Step`:
name, knobs, candidates by budget, ``measure`` → a table of one row per candidate,
``choose`` → the chosen candidate and the reason; :func:`apply_choice` fixes the choice in
the :class:`~erg_jax.batch.guide.context.Context`). The rules are plain functions of a
table (:func:`pd_rule`, :func:`horizon_rule`, :func:`smallest_quiet`, :func:`kappa_rule`,
:func:`eterm_rule`, :func:`best_feasible`, :func:`smallest_feasible`):

1. ``pd`` (guideline 1): K_P, K_D. Regulation without the ERG or any constraint: the PD+g
   loop alone on a step of ``pd_step`` rad of one joint at a time, on the config's plant;
   per candidate the worst joint's 5 % settling time and overshoot, and the stiffness a
   person meets at the flange (largest eigenvalue of (J_v K_P⁻¹ J_vᵀ)⁻¹ at q0, N/m).
   Candidates: the config's gains times s (K_D times √s, the same damping ratio), times a
   damping factor in ``full``. Feasible: every joint settles within the window with an
   overshoot ≤ :data:`MAX_OVERSHOOT`. Choice: among the feasible candidates on the front
   (settling time against stiffness), the smallest w·T̂ + (1 − w)·k̂, T̂ and k̂ scaled to
   [0, 1] over the front; ``--prefer`` gives w: fast = 1, soft = 0, balanced = 0.5 (the
   default), or a number in [0, 1].
2. ``horizon`` (guideline 2): n_pred × dt_pred, structural (compiled once per value).
   Per candidate: the falsifier's static worlds (:mod:`erg_jax.batch.adversary.worlds`, drawn as
   ``erg-jax falsify``'s random method draws them, nominal robot: a violation of a guarded
   limit there is the law's), sampled fast people (reach and intrusion only) with model
   error (contact rates, distance) and the single-instance controller's measured update
   time on this machine (:class:`erg_jax.deploy.controller.Controller`; median, p99 and
   max). Feasible: no falsifier violation and a median ≤ ``realtime_fraction`` × t_erg
   (:data:`~erg_jax.batch.guide.context.REALTIME_FRACTION`). Choice: the shortest horizon
   whose robot-moving and any-contact counts with the fast people equal the best feasible
   ones (a longer one buys nothing measured here and costs compute).
3. ``eta`` (guideline 3): η. Obstacle-free joint steps with model error; q_v's chattering
   near q_r (within :data:`~erg_jax.batch.guide.measure.NEAR_REFERENCE` rad): the
   high-frequency share of q̇_v, ‖Δq̇_v‖_rms / (2 ‖q̇_v‖_rms + ε) (1 = an oscillation at the
   50 Hz Nyquist rate, ~0 = a smooth motion), and q_v's convergence time to within
   :data:`~erg_jax.batch.guide.measure.CONVERGED` rad of q_r.
   Choice: the smallest η with no chattering (share ≤ :data:`CHATTER_MAX` on every
   scenario) and a finite convergence time.
4. ``eta_obstacles`` (guideline 4): η_w = η_s = η_c, the same measurement near obstacles
   (robot–person distance below :data:`~erg_jax.batch.guide.measure.NEAR_OBSTACLE` m) on the
   training people. Choice: the smallest value with no chattering.
5. ``kappa`` (guideline 5): every DSM gain times one factor c (their ratios are kept:
   "the DSMs of the active constraints have the same order of magnitude"), on the
   training people with model error. Feasible (as ``erg-jax tune``'s constraints,
   Deb's rules): no guarded plant violation, no non-finite rollout, no contact with the
   robot moving, none over the ISO/TS 15066 energy. Choice: the smallest feasible c whose
   mean tracking error is within :data:`NO_FURTHER_GAIN` of the best feasible one
   ("until no further performance increase is obtained").
6. ``e_term`` (guideline 6): obstacle-free steps with the sampled model error. Choice: the
   largest E_term such that it and every smaller candidate reach no fail-safe limit
   (torque, joint range and speed, Cartesian speeds) on any draw.
7. ``zeta`` (guideline 7): ζ_s = ζ_c on the training people; a candidate beyond the stated
   sensing range (``--sensing-range``, default :data:`~erg_jax.batch.guide.context.SENSING_RANGE`
   m) is refused, not simulated. Choice: the feasible one with the smallest mean tracking error.
8. ``delta`` (guideline 8): δ_s = δ_c (below the chosen ζ) on the training people with
   model error. Choice: the smallest feasible δ.

Every step but ``horizon`` is one batched :func:`erg_jax.batch.evaluate.evaluate` call
(horizon: one per candidate and measurement, as each is its own compiled shape); all the
people measurements of one horizon share one compiled function (same experiment, same
drawn fields, same chunk, same :func:`~erg_jax.batch.guide.measure.guide_metrics`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from erg_jax.batch.guide.context import STEP_TARGETS, Context
from erg_jax.batch.guide.measure import flange_stiffness, pd_responses, update_latency

__all__ = ["Step", "STEPS", "apply_choice", "pd_rule", "horizon_rule", "smallest_quiet", "kappa_rule", "eterm_rule",
           "best_feasible", "smallest_feasible", "MAX_OVERSHOOT", "CHATTER_MAX", "NO_FURTHER_GAIN", "PREFER", "KAPPAS"]

#: largest overshoot of a joint's step response a PD candidate may have (fraction of the step): the paper
#: calls its own gains "moderately aggressive (e.g. including some overshoots)"
MAX_OVERSHOOT = 0.5
#: largest high-frequency share of q̇_v that is not chattering: a monotone geometric approach
#: q̇_v,k+1 = r q̇_v,k (0 ≤ r ≤ 1) has share (1 − r)/2 ≤ 0.5; above 0.5 q̇_v reverses between
#: updates more than it decays (a pure period-2 oscillation has share 1)
CHATTER_MAX = 0.5
#: guideline 5's "no further performance increase": within this fraction of the best
NO_FURTHER_GAIN = 0.01
#: --prefer names → the weight w of settling time against stiffness (step 1)
PREFER = {"fast": 1.0, "balanced": 0.5, "soft": 0.0}
#: the DSM gains step 5 scales by one common factor
KAPPAS = ("kappa_tau", "kappa_q", "kappa_qd", "kappa_x", "kappa_w", "kappa_s", "kappa_c", "kappa_e")


def _constraint_excess(m: dict, guarded: list[str]) -> np.ndarray:
    """(P,) total excess as ``erg-jax tune`` counts it (static = "guarded", no contact with the
    robot moving, none over the energy limit): 0 = feasible."""
    from erg_jax.batch import ranking

    return ranking.excess(m, ranking.Constraints(tuple(guarded)))[0]


@dataclasses.dataclass(frozen=True)
class Step:
    """One guideline as a measurement.

    name: the step's id (state file, figures); guideline: the paper's number(s);
    knobs: the config keys it fixes; candidates(ctx) → list of {field: value};
    measure(ctx, candidates) → table {column: list, one entry per candidate};
    choose(ctx, candidates, table) → (index of the chosen candidate, reason);
    x: the table column plotted on the x axis, ys: (column, low column, high column, label) curves."""

    name: str
    guideline: str
    title: str
    knobs: tuple
    candidates: Callable
    measure: Callable
    choose: Callable
    x: str
    ys: tuple
    log_x: bool = False


def _pd_candidates(ctx) -> list[dict]:
    kp0, kd0 = np.asarray(ctx.paper("kp")), np.asarray(ctx.paper("kd"))
    return [{"kp": (s * kp0).tolist(), "kd": (d * math.sqrt(s) * kd0).tolist()}
            for s in ctx.budget.pd_scales for d in ctx.budget.pd_damping]


def _pd_measure(ctx, cands) -> dict:
    ex = ctx.experiment("free")
    kp = np.asarray([c["kp"] for c in cands])
    kd = np.asarray([c["kd"] for c in cands])
    b = ctx.budget
    plant = ex.world.plant
    over, settle, fin = pd_responses(plant, ex.params, ex.world.q0, kp, kd, b.pd_step,
                                     int(round(b.pd_duration / plant.dt)))
    kp0 = np.asarray(ctx.paper("kp"))
    return {"kp_scale": (kp[:, 0] / kp0[0]).tolist(), "kd_factor": (kd[:, 0] / (np.asarray(ctx.paper("kd"))[0]
                                                                            * np.sqrt(kp[:, 0] / kp0[0]))).tolist(),
            "settling_s": [float("inf") if np.isnan(r).any() else float(np.max(r)) for r in settle],
            "settling_mean_s": [float("inf") if np.isnan(r).any() else float(np.mean(r)) for r in settle],
            "overshoot": over.max(axis=1).tolist(), "finite": fin.tolist(),
            "stiffness_n_per_m": flange_stiffness(ex.params.model, ex.world.q0, kp).tolist()}


def pd_rule(table: dict, w: float) -> tuple[int, str]:
    """Step 1's selection rule (see the module docstring)."""
    t = np.asarray(table["settling_s"], float)
    k = np.asarray(table["stiffness_n_per_m"], float)
    feas = np.isfinite(t) & (np.asarray(table["overshoot"]) <= MAX_OVERSHOOT) & np.asarray(table["finite"], bool)
    idx = np.flatnonzero(feas)
    if idx.size == 0:
        i = int(np.argmin(np.asarray(table["overshoot"])))
        return i, "no candidate settles within the window with a small overshoot: the least overshooting is kept"
    front = [i for i in idx if not any((t[j] <= t[i]) & (k[j] <= k[i]) & ((t[j] < t[i]) | (k[j] < k[i])) for j in idx)]
    tf, kf = t[front], k[front]
    scale = lambda x: (x - x.min()) / (x.max() - x.min()) if x.max() > x.min() else np.zeros_like(x)  # noqa: E731
    score = w * scale(tf) + (1 - w) * scale(kf)
    i = int(front[int(np.argmin(score))])
    return i, (f"{len(front)} of {len(idx)} feasible candidates on the front (worst-joint settling time against flange "
               f"stiffness); with w = {w:g} (1 = fast, 0 = soft) the smallest w·T̂ + (1−w)·k̂ is K_P × "
               f"{table['kp_scale'][i]:.3g}: settling {t[i]:.3f} s, overshoot {100 * table['overshoot'][i]:.1f} %, "
               f"flange stiffness {k[i]:.0f} N/m")


def _pd_choose(ctx, cands, table):
    return pd_rule(table, ctx.prefer)


def _horizon_candidates(ctx) -> list[dict]:
    return [{"n_pred": int(n), "dt_pred": float(dt)} for n, dt in ctx.budget.horizons]


def _horizon_measure(ctx, cands) -> dict:
    from erg_jax.batch import stats

    b = ctx.budget
    guarded = ctx.guarded()
    rows = {k: [] for k in ("horizon_s", "n_pred", "dt_pred", "world_violations", "worlds", "fast_robot_moving",
                            "fast_contacts", "fast_people", "fast_min_distance", "fast_min_distance_lo",
                            "fast_min_distance_hi", "tracking_error", "latency_p50_ms", "latency_p99_ms",
                            "latency_max_ms", "nonfinite")}
    for c in cands:
        n, dt = c["n_pred"], c["dt_pred"]
        ctx.say(f"    horizon {n} × {dt * 1e3:g} ms")
        rows["horizon_s"].append(n * dt)
        rows["n_pred"].append(n)
        rows["dt_pred"].append(dt)
        nonfinite = 0
        if b.worlds > 0:
            m = ctx.evaluate("worlds", [c], n_pred=n)
            viol = np.asarray(m["nonfinite"][0], bool).copy()
            for k in guarded:
                viol |= np.asarray(m[k][0]) > 0
            rows["world_violations"].append(int(viol.sum()))
            nonfinite += int(np.sum(m["nonfinite"]))
        else:
            rows["world_violations"].append(0)
        rows["worlds"].append(b.worlds)
        if ctx.has_people:
            m = ctx.evaluate("fast", [c], n_pred=n)
            rows["fast_robot_moving"].append(int(np.sum(m["contact_robot_moving"][0] > 0)))
            rows["fast_contacts"].append(int(np.sum(m["contact_count"][0] > 0)))
            rows["fast_people"].append(int(m["contact_count"].shape[1]))
            d = stats.mean(m["min_distance"][0])
            rows["fast_min_distance"].append(d["mean"])
            rows["fast_min_distance_lo"].append(d["ci95"][0])
            rows["fast_min_distance_hi"].append(d["ci95"][1])
            rows["tracking_error"].append(float(np.mean(m["tracking_error_integral"][0])))
            nonfinite += int(np.sum(m["nonfinite"]))
        else:
            for k in ("fast_robot_moving", "fast_contacts", "fast_people"):
                rows[k].append(0)
            for k in ("fast_min_distance", "fast_min_distance_lo", "fast_min_distance_hi", "tracking_error"):
                rows[k].append(None)
        rows["nonfinite"].append(nonfinite)
        if b.latency_repeats > 0:
            lat = _latency(ctx, n, dt)
            rows["latency_p50_ms"].append(1e3 * lat["p50"])
            rows["latency_p99_ms"].append(1e3 * lat["p99"])
            rows["latency_max_ms"].append(1e3 * lat["max"])
        else:
            for k in ("latency_p50_ms", "latency_p99_ms", "latency_max_ms"):
                rows[k].append(None)
    return rows


def _latency(ctx, n_pred, dt_pred) -> dict:
    import jax

    values = {**ctx.fixed, "n_pred": n_pred, "dt_pred": dt_pred}
    settings = ctx.settings(values).controller
    ex = ctx.experiment("free")
    q0 = np.asarray(ex.world.q0, np.float64)
    obstacles = None
    if ctx.has_people:
        exp = ctx.experiment("people")
        obstacles = jax.tree.map(lambda x: np.asarray(x[0], np.float64), exp.world.obstacles)
    return update_latency(settings, q0, np.asarray(STEP_TARGETS[0]), obstacles, ctx.budget.latency_repeats)


def horizon_rule(table: dict, budget_ms: float | None) -> tuple[int, str]:
    """Step 2's selection rule (see the module docstring)."""
    n = len(table["n_pred"])
    lat = table["latency_p50_ms"]
    rt = [budget_ms is None or lat[i] is None or lat[i] <= budget_ms for i in range(n)]
    feas = [rt[i] and table["world_violations"][i] == 0 and table["nonfinite"][i] == 0 for i in range(n)]
    idx = [i for i in range(n) if feas[i]]
    if not idx:
        i = min(range(n), key=lambda i: (table["world_violations"][i] + table["nonfinite"][i], not rt[i],
                                         table["horizon_s"][i]))
        return i, "no horizon is both free of falsifier violations and within the real-time budget: the one with the " \
                  "fewest violations is kept (see the table)"
    best = min((table["fast_robot_moving"][i], table["fast_contacts"][i]) for i in idx)
    ties = [i for i in idx if (table["fast_robot_moving"][i], table["fast_contacts"][i]) == best]
    i = min(ties, key=lambda i: (table["horizon_s"][i], table["n_pred"][i]))
    why = (f"{len(idx)} of {n} horizons feasible (no falsifier violation in {table['worlds'][i]} worlds"
           + (f", median update ≤ {budget_ms:.2f} ms" if budget_ms is not None and lat[i] is not None else
              ", update time not measured") + f"); the fewest contacts with fast people ({best[0]} with the robot "
           f"moving, {best[1]} in all, of {table['fast_people'][i]}) are reached first at {table['horizon_s'][i]:.3g} s "
           f"({table['n_pred'][i]} × {1e3 * table['dt_pred'][i]:g} ms): a longer horizon buys nothing measured here "
           f"and costs compute")
    return i, why


def _horizon_choose(ctx, cands, table):
    budget = None if ctx.budget.latency_repeats <= 0 else 1e3 * ctx.realtime_fraction * ctx.cfg.erg["t_erg"]
    return horizon_rule(table, budget)


def _chatter_table(m: dict, values, column: str, key: str) -> dict:
    ch = np.asarray(m[column], float)  # (P, S)
    conv = np.asarray(m["qv_converge_time"], float)
    return {key: list(values), "chatter_max": ch.max(axis=1).tolist(), "chatter_mean": ch.mean(axis=1).tolist(),
            "chatter_min": ch.min(axis=1).tolist(),
            "converge_s": [float("inf") if np.isnan(r).any() else float(np.max(r)) for r in conv],
            "converge_mean_s": [float(np.mean(r)) if np.all(np.isfinite(r)) else float("inf") for r in conv],
            "tracking_error": np.asarray(m["tracking_error_integral"], float).mean(axis=1).tolist(),
            "nonfinite": np.asarray(m["nonfinite"]).sum(axis=1).astype(int).tolist()}


def smallest_quiet(values, chatter_max, converge=None, nonfinite=None) -> tuple[int, str]:
    """Steps 3–4's rule: the smallest value with no chattering (and, for η, a finite convergence time)."""
    order = np.argsort(values)
    for i in order:
        ok = chatter_max[i] <= CHATTER_MAX and (converge is None or np.isfinite(converge[i])) \
            and (nonfinite is None or nonfinite[i] == 0)
        if ok:
            return int(i), (f"the smallest value whose q̇_v high-frequency share stays ≤ {CHATTER_MAX:g} on every "
                            f"scenario ({chatter_max[i]:.3f})" + ("" if converge is None else
                                                                   f", q_v converging in {converge[i]:.2f} s"))
    i = int(order[-1])
    return i, f"every value chatters (share > {CHATTER_MAX:g}) or never converges: the largest, {values[i]:g}, is kept"


def _eta_candidates(ctx):
    return [{"eta": float(v)} for v in ctx.budget.etas]


def _eta_measure(ctx, cands):
    m = ctx.evaluate("free", cands)
    return _chatter_table(m, [c["eta"] for c in cands], "qv_chatter_reference", "eta")


def _eta_choose(ctx, cands, t):
    return smallest_quiet(t["eta"], t["chatter_max"], t["converge_s"], t["nonfinite"])


def _eta_obs_candidates(ctx):
    return [{"eta_w": float(v), "eta_s": float(v), "eta_c": float(v)} for v in ctx.budget.eta_obstacles]


def _eta_obs_measure(ctx, cands):
    m = ctx.evaluate("people", cands)
    t = _chatter_table(m, [c["eta_s"] for c in cands], "qv_chatter_obstacle", "eta_obstacles")
    t["converge_s"] = [None] * len(cands)  # a moving reference: no convergence to speak of
    t["converge_mean_s"] = [None] * len(cands)
    return t


def _eta_obs_choose(ctx, cands, t):
    return smallest_quiet(t["eta_obstacles"], t["chatter_max"], None, t["nonfinite"])


def _safety_table(ctx, m: dict, values, key: str) -> dict:
    from erg_jax.batch import stats

    excess = _constraint_excess(m, ctx.guarded())
    te = np.asarray(m["tracking_error_integral"], float)
    rows = {key: list(values), "excess": excess.tolist(), "feasible": (excess <= 0).tolist()}
    for name, col in (("tracking_error", te), ("min_distance", np.asarray(m["min_distance"], float))):
        ms = [stats.mean(r) for r in col]
        rows[name] = [x["mean"] for x in ms]
        rows[name + "_lo"] = [x["ci95"][0] for x in ms]
        rows[name + "_hi"] = [x["ci95"][1] for x in ms]
    rows["robot_moving_contacts"] = np.sum(m["contact_robot_moving"] > 0, axis=1).astype(int).tolist()
    rows["contacts"] = np.sum(m["contact_count"] > 0, axis=1).astype(int).tolist()
    rows["standstill"] = np.asarray(m["standstill_fraction"], float).mean(axis=1).tolist()
    rows["scenarios"] = [int(te.shape[1])] * te.shape[0]
    return rows


def _kappa_candidates(ctx):
    return [{k: float(s * ctx.paper(k)) for k in KAPPAS} | {"_scale": float(s)} for s in ctx.budget.kappa_scales]


def _strip(cands):
    return [{k: v for k, v in c.items() if not k.startswith("_")} for c in cands]


def _kappa_measure(ctx, cands):
    m = ctx.evaluate("people", _strip(cands))
    return _safety_table(ctx, m, [c["_scale"] for c in cands], "kappa_scale")


def kappa_rule(scales, feasible, objective) -> tuple[int, str]:
    """Step 5's rule: the smallest feasible scale within :data:`NO_FURTHER_GAIN` of the best feasible objective."""
    idx = [i for i in np.argsort(scales) if feasible[i] and objective[i] is not None and np.isfinite(objective[i])]
    if not idx:
        i = int(np.argmin(scales))
        return i, "no scale is feasible: the smallest (the slowest, most cautious) is kept"
    best = min(objective[i] for i in idx)
    for i in idx:
        if objective[i] <= best + NO_FURTHER_GAIN * abs(best):
            return int(i), (f"raising every κ by the same factor: the smallest feasible factor whose mean tracking "
                            f"error ({objective[i]:.4f} rad·s) is within {100 * NO_FURTHER_GAIN:g} % of the best "
                            f"feasible one ({best:.4f}): no further performance increase beyond it")
    raise AssertionError("unreachable")


def _kappa_choose(ctx, cands, t):
    return kappa_rule(t["kappa_scale"], t["feasible"], t["tracking_error"])


def _eterm_candidates(ctx):
    return [{"e_term": float(v)} for v in ctx.budget.e_terms]


def _eterm_measure(ctx, cands):
    from erg_jax.batch.limits import FAIL_SAFE

    m = ctx.evaluate("free", cands)
    fs = np.zeros(m["nonfinite"].shape, int)
    for k in FAIL_SAFE:
        fs += np.asarray(m[k]) > 0
    fs += np.asarray(m["nonfinite"], bool)
    per = np.asarray(m["time_to_target_mean"], float)  # (P, S): NaN where a step never settled
    return {"e_term": [c["e_term"] for c in cands], "fail_safe_scenarios": (fs > 0).sum(axis=1).astype(int).tolist(),
            "scenarios": [int(fs.shape[1])] * len(cands),
            "time_to_target": [float(np.mean(r)) if np.all(np.isfinite(r)) else None for r in per],
            "worst_torque_excess": np.asarray(m["violation_torque"], float).max(axis=1).tolist()}


def eterm_rule(values, fail_safe) -> tuple[int, str]:
    """Step 6's rule: the largest E_term such that it and every smaller candidate hit no fail-safe limit."""
    order = np.argsort(values)
    chosen = None
    for i in order:
        if fail_safe[i] > 0:
            break
        chosen = int(i)
    if chosen is None:
        i = int(order[0])
        return i, f"even the smallest E_term ({values[i]:g} J) reaches a fail-safe limit: it is kept, flagged"
    stop = [values[i] for i in order if fail_safe[i] > 0]
    return chosen, ("increasing E_term, the largest with no fail-safe limit reached on any draw of the model error "
                    "(torque, joint range and speed, Cartesian speeds, 1 kHz plant)"
                    + (f"; the next, {stop[0]:g} J, reaches one" if stop else "; no candidate reached one"))


def _eterm_choose(ctx, cands, t):
    return eterm_rule(t["e_term"], t["fail_safe_scenarios"])


def _zeta_candidates(ctx):
    return [{"zeta_s": float(v), "zeta_c": float(v)} for v in ctx.budget.zetas]


def _in_range(ctx, cands, key):
    return [c[key] <= ctx.sensing_range and c[key] > max(ctx.fixed.get("delta_s", ctx.paper("delta_s")),
                                                          ctx.fixed.get("delta_c", ctx.paper("delta_c")))
            for c in cands]


def _zeta_measure(ctx, cands):
    ok = _in_range(ctx, cands, "zeta_s")
    sim = [c if ok[i] else {} for i, c in enumerate(cands)]  # a refused candidate is not simulated (its row: NaN)
    m = ctx.evaluate("people", sim)
    t = _safety_table(ctx, m, [c["zeta_s"] for c in cands], "zeta")
    t["within_sensing_range"] = ok
    for i, good in enumerate(ok):
        if not good:
            t["feasible"][i] = False
            for k in ("tracking_error", "tracking_error_lo", "tracking_error_hi", "min_distance", "min_distance_lo",
                      "min_distance_hi"):
                t[k][i] = None
    return t


def best_feasible(values, feasible, objective) -> tuple[int, str]:
    """Step 7's rule: the feasible candidate with the smallest mean objective (ties: the smaller value)."""
    idx = [i for i in range(len(values)) if feasible[i] and objective[i] is not None and np.isfinite(objective[i])]
    if not idx:
        i = int(np.argmax(values))
        return i, "no candidate is feasible: the largest (earliest repulsion) is kept, flagged"
    i = min(idx, key=lambda i: (objective[i], values[i]))
    return i, (f"{len(idx)} of {len(values)} feasible (within the sensing range, no guarded violation, no contact "
               f"with the robot moving or over the energy limit); the smallest mean tracking error ({objective[i]:.4f} "
               f"rad·s)")


def _zeta_choose(ctx, cands, t):
    i, why = best_feasible(t["zeta"], t["feasible"], t["tracking_error"])
    return i, why + f"; sensing range stated: {ctx.sensing_range:g} m"


def _delta_candidates(ctx):
    zeta = min(ctx.fixed.get("zeta_s", ctx.paper("zeta_s")), ctx.fixed.get("zeta_c", ctx.paper("zeta_c")))
    return [{"delta_s": float(v), "delta_c": float(v)} for v in ctx.budget.deltas if v < zeta]


def _delta_measure(ctx, cands):
    m = ctx.evaluate("people", cands)
    return _safety_table(ctx, m, [c["delta_s"] for c in cands], "delta")


def smallest_feasible(values, feasible, excess) -> tuple[int, str]:
    """Step 8's rule: the smallest strictly positive feasible δ (none: the least excess, then the largest)."""
    idx = [i for i in np.argsort(values) if feasible[i]]
    if idx:
        i = int(idx[0])
        return i, ("the smallest δ with no guarded violation, no contact with the robot moving and none over the "
                   "energy limit under the sampled model error")
    i = int(min(range(len(values)), key=lambda i: (excess[i], -values[i])))
    return i, "no δ is feasible: the one with the least constraint excess is kept, flagged"


def _delta_choose(ctx, cands, t):
    return smallest_feasible(t["delta"], t["feasible"], t["excess"])


STEPS: tuple[Step, ...] = (
    Step("pd", "1", "PD gains: regulation without constraints", ("pd.kp", "pd.kd"), _pd_candidates, _pd_measure,
         _pd_choose, "stiffness_n_per_m", (("settling_s", None, None, "worst-joint 5 % settling time (s)"),
                                           ("overshoot", None, None, "worst overshoot (fraction of the step)"))),
    Step("horizon", "2", "Prediction horizon n_pred × dt_pred", ("erg.n_pred", "erg.dt_pred"), _horizon_candidates,
         _horizon_measure, _horizon_choose, "horizon_s",
         (("fast_min_distance", "fast_min_distance_lo", "fast_min_distance_hi", "fast people: mean min distance (m)"),
          ("latency_p50_ms", "latency_p50_ms", "latency_p99_ms", "update time: median, bar to p99 (ms)"),
          ("world_violations", None, None, "falsifier worlds violated"))),
    Step("eta", "3", "Attraction smoothing η", ("erg.eta",), _eta_candidates, _eta_measure, _eta_choose, "eta",
         (("chatter_max", "chatter_min", "chatter_max", "q̇_v high-frequency share near q_r (min–max)"),
          ("converge_s", None, None, "q_v convergence time (s)")), log_x=True),
    Step("eta_obstacles", "4", "Repulsion smoothing η_w, η_s, η_c", ("erg.eta_w", "erg.eta_s", "erg.eta_c"),
         _eta_obs_candidates, _eta_obs_measure, _eta_obs_choose, "eta_obstacles",
         (("chatter_max", "chatter_min", "chatter_max", "q̇_v high-frequency share near obstacles (min–max)"),
          ("tracking_error", None, None, "mean tracking error (rad·s)")), log_x=True),
    Step("kappa", "5", "DSM gains κ (one common factor)", tuple(f"erg.{k}" for k in KAPPAS), _kappa_candidates,
         _kappa_measure, _kappa_choose, "kappa_scale",
         (("tracking_error", "tracking_error_lo", "tracking_error_hi", "mean tracking error (rad·s)"),
          ("excess", None, None, "constraint excess (0 = feasible)")), log_x=True),
    Step("e_term", "6", "Terminal energy E_term", ("erg.e_term",), _eterm_candidates, _eterm_measure, _eterm_choose,
         "e_term", (("fail_safe_scenarios", None, None, "draws reaching a fail-safe limit"),
                    ("time_to_target", None, None, "mean time to target (s)")), log_x=True),
    Step("zeta", "7", "Influence margins ζ_s, ζ_c", ("erg.zeta_s", "erg.zeta_c"), _zeta_candidates, _zeta_measure,
         _zeta_choose, "zeta", (("tracking_error", "tracking_error_lo", "tracking_error_hi",
                                 "mean tracking error (rad·s)"),
                                ("min_distance", "min_distance_lo", "min_distance_hi", "mean min distance (m)"))),
    Step("delta", "8", "Static safety margins δ_s, δ_c", ("erg.delta_s", "erg.delta_c"), _delta_candidates,
         _delta_measure, _delta_choose, "delta",
         (("min_distance", "min_distance_lo", "min_distance_hi", "mean min distance (m)"),
          ("excess", None, None, "constraint excess (0 = feasible)")), log_x=True),
)


def apply_choice(ctx: Context, step_name: str, choice: dict) -> None:
    """Fix a step's chosen values in the context (the next steps measure with them)."""
    if step_name == "horizon":
        ctx.horizon = (int(choice["n_pred"]), float(choice["dt_pred"]))
        ctx.fixed["dt_pred"] = float(choice["dt_pred"])
    else:
        ctx.fixed.update({k: v for k, v in choice.items() if not k.startswith("_")})
