"""Adversaries compared by the rollouts they need to find a harm, over seeds, against random points.

An adversary's silence means something only where it finds harms that random sampling would
need many more rollouts to find. :func:`first_harms` runs each adversary
(:class:`erg_jax.batch.adversary.searchers.Adversary`) with each seed on one case, every run
stopped at its first harm or at ``budget`` rollouts, and says per adversary: the rollouts to the
first harm of each seed (None past the budget), the share of seeds that found one, and the
median. Random points are an adversary like the others (``Adversary("random")``); where the
case's harm rate p is known, random's own law is exact besides: the first harm after a geometric
number of rollouts, found within B with probability 1 − (1 − p)^B, median ⌈ln 2 / −ln(1 − p)⌉.

Cases:

- :func:`planted`: a harm planted in a corner of the people × model-error cube (d = 22 as Exp 6
  with the realistic model error): the person starting early, fast, reaching at one height
  (3 of 22 coordinates, base mass :data:`PLANTED_MASS`), with a score that is the scaled
  distance into the region. ``plateau``: the same region, the score flat at 2 cm outside a
  neighbourhood of it (as most people score, walking into an arm at rest) with a small
  deterministic ripple, so a search learns little far from the harm.
- :func:`setting_case`: a config's setting on its own people cube (:mod:`erg_jax.batch.adversary.people`),
  every generation one batched evaluation.
"""

from __future__ import annotations

import math

import numpy as np

from erg_jax.batch.adversary import searchers

__all__ = ["planted", "setting_case", "first_harms", "random_law", "paired", "paired_lines", "is_vs_mc", "is_vs_mc_lines",
           "planted_study", "setting_study", "CANDIDATES",
           "PLANTED_MASS", "PLANTED_DIM", "PAIRED_EVENTS"]

#: the cube of the planted case: Exp 6's people (13) × the realistic model error's ranged fields (9)
PLANTED_DIM = 22
#: the planted region: coordinate → (low, high) of the harmful interval
_REGION = {11: (0.0, 0.1), 9: (0.85, 1.0), 6: (0.4, 0.6)}  # start, peak speed, reach height
#: the planted region's base mass
PLANTED_MASS = float(np.prod([hi - lo for lo, hi in _REGION.values()]))


def planted(kind: str = "graded"):
    """``evaluate(u, i)`` → (score, harm) of the planted case (the module docstring): ``graded``
    or ``plateau``."""
    if kind not in ("graded", "plateau"):
        raise ValueError(f"kind = {kind!r}: must be 'graded' or 'plateau'")

    def score_of(u):
        u = np.asarray(u, np.float64)
        parts = []
        for j, (lo, hi) in _REGION.items():
            half, mid = (hi - lo) / 2, (hi + lo) / 2
            parts.append((np.abs(u[:, j] - mid) - half) / max(half, 1e-9))  # < 0 inside, in half-widths
        s = 0.01 * np.max(parts, axis=0)  # metres-like: 1 cm a half-width
        if kind == "plateau":
            ripple = 0.002 * np.sin(37.0 * u @ np.linspace(1.0, 2.0, u.shape[1]))
            s = np.where(s < 0.02, s, 0.02 + ripple)
        return s

    def evaluate(u, i):
        s = score_of(u)
        return s, s < 0

    return evaluate


def setting_case(cfg, params, event: str, guarded, *, mismatch="realistic", mismatch_seed: int = 7, weights=None,
                 chunk: int | None = None, backend: str | None = None, first_index: int = 0):
    """``(evaluate, dim)`` of a setting on its config's people cube: ``params`` one parameter set
    (a leading axis of 1), ``event`` the harm (:data:`erg_jax.batch.adversary.people.EVENTS`);
    rollout i of a run has key ``first_index + i`` (a run of seed s: pass ``first_index`` = s · 10^5)."""
    from erg_jax.batch.adversary import people

    space = people.space(cfg, weights=weights, mismatch=mismatch, mismatch_seed=mismatch_seed, backend=backend)

    def evaluate(u, i):
        m = {k: np.asarray(v)[0] for k, v in space.evaluate(params, u, first_index + np.asarray(i),
                                                             chunk=chunk).items()}
        return people.scores(m, event, guarded), people.harmed(m, event, guarded)

    return evaluate, space.dim


def first_harms(case, dim: int, adversaries: dict, seeds, budget: int, say=None) -> dict:
    """Per adversary (name → :class:`erg_jax.batch.adversary.searchers.Adversary`), each seed's
    rollouts to the first harm on ``case`` (``evaluate(u, i)``, or a function of the seed that
    returns one: a case whose rollouts need their own keys per seed), and their summary: found
    (seeds that found a harm within ``budget``), the median (None where half or more found none)
    and the mean rollouts a run spent."""
    out = {}
    for name, adv in adversaries.items():
        firsts, spent = [], []
        for seed in seeds:
            evaluate = case(seed) if getattr(case, "per_seed", False) else case
            r = searchers.hunt(evaluate, dim, budget, adv, seed, stop_at_harm=True)
            firsts.append(r["first_harm_after"])
            spent.append(int(r["u"].shape[0]))
            if say:
                say(f"  {name} seed {seed}: first harm after {r['first_harm_after']} ({spent[-1]} rollouts)")
        found = [f for f in firsts if f is not None]
        ordered = sorted(f if f is not None else math.inf for f in firsts)
        med = ordered[(len(ordered) - 1) // 2] if ordered else math.inf
        out[name] = {"adversary": adv.record(dim), "first_harm_after": firsts, "found": len(found),
                     "seeds": len(firsts), "median": None if math.isinf(med) else int(med),
                     "mean_rollouts_spent": float(np.mean(spent)), "budget": budget}
    return out


def random_law(p: float, budget: int) -> dict:
    """Random sampling's rollouts to the first harm where the harm rate is ``p``: geometric, found
    within ``budget`` with probability 1 − (1 − p)^budget, its median and mean."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p = {p!r}: must be in (0, 1)")
    return {"p": p, "found_within_budget": 1.0 - (1.0 - p) ** budget,
            "median": int(math.ceil(math.log(2.0) / -math.log1p(-p))), "mean": 1.0 / p, "budget": budget}


#: the harms a paired validation compares: the safety case's count first, the other beside it
PAIRED_EVENTS = ("first_contact_robot_moving", "contact_robot_moving")


def _table(folder) -> dict:
    import pyarrow.parquet as pq

    t = pq.read_table(folder / "metrics.parquet" if hasattr(folder, "joinpath") else f"{folder}/metrics.parquet")
    return {k: t.column(k).to_numpy() for k in t.column_names}


def paired(folder_a, folder_b) -> dict:
    """Two plain ``erg-jax estimate --method mc`` folders of the same people (the same seed, point by
    point: checked), compared pair by pair: each harm of :data:`PAIRED_EVENTS` counted with its exact
    one-sided upper 95 % bound, the people only one setting harmed, the exact one-sided binomial
    (McNemar) p-value of A harming more people than B, and the tracking error's paired difference
    A − B with its t 95 % interval."""
    import pathlib

    from scipy import stats as sps

    from erg_jax.batch import stats

    a, b = _table(pathlib.Path(folder_a)), _table(pathlib.Path(folder_b))
    cols = [k for k in a if k.startswith("u.")]
    if a["harm"].shape != b["harm"].shape or any(not np.array_equal(a[k], b[k]) for k in cols):
        raise ValueError(f"{folder_a} and {folder_b} do not hold the same people point by point")
    out = {"n": int(a["harm"].shape[0]), "events": {}}
    for e in PAIRED_EVENTS:
        ha, hb = np.asarray(a[e]) > 0, np.asarray(b[e]) > 0
        only_a, only_b = int((ha & ~hb).sum()), int((hb & ~ha).sum())
        n = only_a + only_b
        out["events"][e] = {
            "a": {"count": int(ha.sum()), "upper95_one_sided": stats.one_sided(int(ha.sum()), ha.size)[1]},
            "b": {"count": int(hb.sum()), "upper95_one_sided": stats.one_sided(int(hb.sum()), hb.size)[1]},
            "only_a": only_a, "only_b": only_b,
            "p_a_harms_more": float(sps.binom.sf(only_a - 1, n, 0.5)) if n else 1.0}
    d = np.asarray(a["tracking_error_integral"], np.float64) - np.asarray(b["tracking_error_integral"], np.float64)
    out["tracking_difference"] = stats.mean(d)
    out["tracking"] = {"a": stats.mean(a["tracking_error_integral"]), "b": stats.mean(b["tracking_error_integral"])}
    return out


def paired_lines(folder_a, folder_b) -> str:
    """:func:`paired` as the lines a log keeps."""
    p = paired(folder_a, folder_b)
    ta, tb, d = p["tracking"]["a"], p["tracking"]["b"], p["tracking_difference"]
    lines = [f"paired on {p['n']} people: A = {folder_a}, B = {folder_b}",
             f"  tracking error integral: A {ta['mean']:.4g} [{ta['ci95'][0]:.4g}, {ta['ci95'][1]:.4g}], B {tb['mean']:.4g}"
             f" [{tb['ci95'][0]:.4g}, {tb['ci95'][1]:.4g}]; A - B {d['mean']:.4g} [{d['ci95'][0]:.4g}, {d['ci95'][1]:.4g}]"
             f" ({100 * d['mean'] / tb['mean']:+.1f} %)"]
    for e, v in p["events"].items():
        lines.append(f"  {e}: A {v['a']['count']}/{p['n']} (upper 95 % {v['a']['upper95_one_sided']:.4f}), B "
                     f"{v['b']['count']}/{p['n']} (upper 95 % {v['b']['upper95_one_sided']:.4f}); only A {v['only_a']}, "
                     f"only B {v['only_b']}, P(A harms more) = {v['p_a_harms_more']:.3g} (exact one-sided binomial)")
    return "\n".join(lines)


def is_vs_mc(mc_folder, ce_folder) -> dict:
    """Importance sampling (an ``estimate --method ce`` folder) against plain Monte Carlo (a
    ``--method mc`` folder) of the same harm and setting: each estimate with its relative error,
    and the ratio of rollouts at equal relative error, (1 − p)/(p · RE_ce²) / rollouts_ce, with p
    plain Monte Carlo's rate (the larger run's) and with the estimate's own."""
    import json
    import pathlib

    mc = json.loads((pathlib.Path(mc_folder) / "summary.json").read_text())["estimate"]
    ce = json.loads((pathlib.Path(ce_folder) / "summary.json").read_text())["estimate"]
    if mc["event"] != ce["event"]:
        raise ValueError(f"{mc_folder} estimates {mc['event']}, {ce_folder} {ce['event']}")
    p, n = mc["rate"]["rate"], mc["rollouts"]
    re_mc = math.sqrt((1 - p) / (n * p)) if p > 0 else math.inf
    re_ce = ce.get("relative_error", math.inf)
    out = {"event": mc["event"], "mc": {"rate": mc["rate"], "rollouts": n, "relative_error": re_mc},
           "ce": {"estimate": ce["estimate"], "ci95": ce["ci95"], "rollouts": ce["rollouts"], "relative_error": re_ce,
                  "ess": ce["ess"], "harms": ce["harms"]}}
    for label, q in (("ratio_at_mc_rate", p), ("ratio_at_ce_estimate", ce["estimate"])):
        ok = q > 0 and math.isfinite(re_ce) and re_ce > 0
        out[label] = (1 - q) / (q * re_ce**2) / ce["rollouts"] if ok else None
    lo, hi = mc["rate"]["ci95"]
    out["ce_inside_mc_interval"] = bool(lo <= ce["estimate"] <= hi)
    return out


def is_vs_mc_lines(mc_folder, ce_folder) -> str:
    """:func:`is_vs_mc` as the lines a log keeps."""
    r = is_vs_mc(mc_folder, ce_folder)
    mc, ce = r["mc"], r["ce"]
    fmt = lambda x: "none" if x is None else f"{x:.2f}x"  # noqa: E731
    return "\n".join([
        f"{r['event']}: plain Monte Carlo {mc['rate']['count']}/{mc['rollouts']} = {mc['rate']['rate']:.4g} "
        f"[{mc['rate']['ci95'][0]:.4g}, {mc['rate']['ci95'][1]:.4g}], relative error {mc['relative_error']:.3f}",
        f"  cross-entropy (pooled) {ce['estimate']:.4g} [{ce['ci95'][0]:.4g}, {ce['ci95'][1]:.4g}] from "
        f"{ce['rollouts']} rollouts ({ce['harms']} harms, ESS {ce['ess']:.0f}), relative error {ce['relative_error']:.3f}; "
        f"inside plain Monte Carlo's interval: {r['ce_inside_mc_interval']}",
        f"  plain Monte Carlo rollouts for the same relative error / importance sampling's: {fmt(r['ratio_at_mc_rate'])} "
        f"(at plain Monte Carlo's rate), {fmt(r['ratio_at_ce_estimate'])} (at the estimate)"])


#: the adversaries measured on the planted cases (docs/evidence.md; results/studies/adversaries/): name → search
CANDIDATES = {
    "random": searchers.Adversary("random", 16),
    "cmaes-l13-s0.3": searchers.Adversary("cmaes"),
    "cmaes-l13-s0.15": searchers.Adversary("cmaes", sigma0=0.15),
    "cmaes-l13-s0.5": searchers.Adversary("cmaes", sigma0=0.5),
    "cmaes-l13-s0.7": searchers.Adversary("cmaes", sigma0=0.7),
    "cmaes-l8-s0.5": searchers.Adversary("cmaes", 8, sigma0=0.5),
    "cmaes-l20-s0.5": searchers.Adversary("cmaes", 20, sigma0=0.5),
    "cmaes-l32-s0.3": searchers.Adversary("cmaes", 32),
    "cmaes-l32-s0.5": searchers.Adversary("cmaes", 32, sigma0=0.5),
    "cmaes-l64-s0.3": searchers.Adversary("cmaes", 64),
    "cmaes-l13-s0.3-r3": searchers.Adversary("cmaes", restarts=3),
    "cmaes-l13-s0.5-r1": searchers.Adversary("cmaes", sigma0=0.5, restarts=1),
    "cmaes-l13-s0.5-r3": searchers.Adversary("cmaes", sigma0=0.5, restarts=3),
    "cmaes-l32-s0.3-r3": searchers.Adversary("cmaes", 32, restarts=3),
    "ce-l16-rho0.25": searchers.Adversary("ce", 16, rho=0.25),
    "ce-l24-rho0.15": searchers.Adversary("ce", 24, rho=0.15),
    "ce-l32-rho0.1": searchers.Adversary("ce", 32),
    "ce-l32-rho0.2": searchers.Adversary("ce", 32, rho=0.2),
    "ce-l32-rho0.1-a0.2": searchers.Adversary("ce", 32, alpha=0.2),
    "ce-l48-rho0.1": searchers.Adversary("ce", 48),
    "ce-l64-rho0.1": searchers.Adversary("ce", 64),
}


def planted_study(out=None, seeds=range(20), budget: int = 512, adversaries=None) -> dict:
    """Every adversary of :data:`CANDIDATES` on both planted cases (the module docstring), each seed
    to its first harm or ``budget``, beside random points' exact law at the planted mass; written
    to ``out`` (JSON) where given. Numpy only: about three minutes on one core."""
    import json
    import pathlib

    adversaries = adversaries or CANDIDATES
    result = {"dim": PLANTED_DIM, "mass": PLANTED_MASS, "region": {str(k): v for k, v in _REGION.items()},
              "budget": budget, "seeds": list(seeds), "random_law": random_law(PLANTED_MASS, budget)}
    for kind in ("graded", "plateau"):
        result[kind] = first_harms(planted(kind), PLANTED_DIM, adversaries, seeds, budget)
    if out is not None:
        pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(out).write_text(json.dumps(result, indent=1) + "\n")
    return result


def setting_study(config_path, overrides=(), *, adversaries: dict, seeds=range(10), budget: int = 52,
                  event: str = "robot_moving_first_contact", mismatch_seed: int = 7, chunk: int | None = None,
                  backend: str | None = None, out=None, say=None) -> dict:
    """Every adversary (name → search) against the setting of ``config_path`` (``overrides`` as
    --set, a tuned file's among them) on its people cube, each seed to its first harm or ``budget``
    (seed s's rollout i has key s · 10^5 + i); written to ``out`` (JSON) where given."""
    import json
    import pathlib

    import jax

    from erg_jax import config
    from erg_jax.batch import limits

    cfg = config.load(config_path, list(overrides))
    guarded = limits.guarded(cfg.erg["dsm"])
    ex = config.experiment(cfg, backend)
    params = jax.tree.map(lambda x: x[None], ex.params)
    dim = setting_case(cfg, params, event, guarded, mismatch_seed=mismatch_seed, chunk=chunk, backend=backend)[1]

    def case(seed):
        return setting_case(cfg, params, event, guarded, mismatch_seed=mismatch_seed, chunk=chunk, backend=backend,
                            first_index=seed * 10**5)[0]

    case.per_seed = True
    result = {"config": str(config_path), "overrides": list(overrides), "event": event, "budget": budget,
              "seeds": list(seeds), "mismatch_seed": mismatch_seed, "plant": ex.backend,
              "by_adversary": first_harms(case, dim, adversaries, seeds, budget, say)}
    if out is not None:
        pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(out).write_text(json.dumps(result, indent=1) + "\n")
    return result
