"""Automatic search of the controller's knobs: ``erg-jax tune PROBLEM.toml``.

A tuning problem (TOML)::

    name = "exp6-margins"
    base = "../configs/exp6.toml"            # relative to the problem file
    overrides = ["scenario.duration=8.0"]
    [free]                                     # the knobs and their ranges
    "erg.kappa_s" = { min = 30.0, max = 600.0, scale = "log" }
    "erg.zeta_s"  = { min = 0.15, max = 0.6 }
    [objective]
    metric = "tracking_error_integral"         # mean over the training motions; minimised
                                               # (or: maximize = "erg.e_term", a free parameter)
    [constraints]                              # feasibility first, then the objective
    static = "guarded"                         # no violation of the limits the DSM guards
                                               # ("fail_safe": the robot's reflex limits; "all": every limit)
    max_robot_moving_rate = 0.0
    max_energy_over_limit_rate = 0.0
    [train]
    count = 16
    seed = 1
    weights = { reach = 0.5, intrusion = 0.2, lean = 0.15, idle = 0.15 }
    [validation]                               # required: never seen by the search
    count = 64
    seed = 1001
    # or, at top level: validation = "train" (the search's own motions, said as such in the results)
    [mismatch]                                 # optional: model error, one draw per motion
    preset = "realistic"                       # (erg_jax.sim.mismatch.MISMATCH)
    [search]
    method = "cmaes"                           # or "sobol"
    population = 16
    generations = 8
    seed = 0
    refine_steps = 0                           # Adam steps (optax) on the gradient afterwards
    refine_lr = 0.02                           # in unit-cube units
    [run]                                      # optional
    chunk = 128                                # rollouts per compiled call (default: as many as fit)

The header and the sampled-people tables are those of sweep files
(:data:`erg_jax.batch.sweep.HEADER`, :data:`erg_jax.batch.sweep.PEOPLE`).

Model error (``[mismatch]``, as in sweep files): each training motion gets its
own draw (stream: the training seed) and each validation motion its own
(stream: the validation seed), so the chosen setting is validated on model
errors the search never saw; the constraints hold over people × model error
(every scenario with its person and its draw), and the gradient refinement
follows the same scenarios. Without training people, ``count`` draws of the
base scenario are the training set (required); a ``count`` that differs from
a people table's count is an error.

Constraint handling is explicit (Deb's rules): a feasible candidate always
ranks ahead of an infeasible one; feasible ones by the objective, infeasible
ones by their total constraint excess. No penalty lets an unsafe setting win.
A candidate the base config's own validation refuses (e.g. a free ζ drawn
below a free δ) is not simulated: it is infeasible with infinite excess and
its reason is recorded (``candidates.parquet`` column ``rejected``).

CMA-ES (Hansen's standard update, in :func:`cmaes_step`, jit-compiled) works
on the unit cube of the free parameters (log-scaled where asked); each
generation's whole population is one batched :func:`erg_jax.batch.evaluate.evaluate`
call. Sobol is the space-filling baseline with the same budget. With
``refine_steps``, Adam (optax) then follows the gradient of the mean training
objective through the rollouts from the best feasible candidate; each step is
re-evaluated and kept only if feasible and better, and ``best.json`` records
whether the refinement helped.

Results folder (written whole: an existing one is replaced only when the run
completes, :func:`erg_jax.files.replace_folder`): ``candidates.parquet``
(every evaluated candidate), ``pareto.csv`` / ``pareto.png`` (feasible
candidates: objective against minimum distance), ``best.json`` (the chosen
setting and the base setting on the *validation* motions: rates with exact
Clopper–Pearson intervals, means with Student-t intervals, each with n),
``tuned.toml`` (the chosen setting, :mod:`erg_jax.deploy.export`; absent when
no candidate is feasible), ``manifest.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time
import tomllib

import numpy as np

from erg_jax import files
from erg_jax.batch import knobs, stats
from erg_jax.batch.limits import FAIL_SAFE, STATIC, guarded as guarded_by
from erg_jax.errors import ErgJaxError
from erg_jax.fields import Checker, Field, Section, integer, number, section, table, text
from erg_jax.sim import mismatch as mismatch_lib

__all__ = ["revalidate", "Problem", "load", "loads", "run", "rank", "cmaes_init", "cmaes_step", "cmaes_ask"]

#: constraints.static: which plant-measured limits a candidate must never exceed
STATIC_SETS = ("guarded", "fail_safe", "all")
_STATIC_ALLOWED = ("must be 'guarded' (limits the DSM guards), 'fail_safe' (the robot's reflex limits: torque, joint "
                   "range, joint speed, Cartesian speeds) or 'all'")
TRAIN = "train"  # validation = "train": validate on the training motions, labelled as such


def _metric_choices() -> list[str]:
    from erg_jax.sim import metrics

    return sorted(set(metrics.METRIC_UNITS) | {"time_to_target_mean"})


def _check_objective(o: dict, c: Checker, prefix: str) -> None:
    if o["metric"] is not None and o["maximize"] is not None:
        c.fail(prefix, {k: v for k, v in o.items() if v is not None},
               "a table with either metric = METRIC (minimised) or maximize = FREE_PARAMETER")
    if o["metric"] is not None and o["metric"] not in _metric_choices():
        c.fail(f"{prefix}.metric", o["metric"], f"must be one of {_metric_choices()}")


def _check_constraints(o: dict, c: Checker, prefix: str) -> None:
    if o["static"] not in STATIC_SETS:
        c.fail(f"{prefix}.static", o["static"], _STATIC_ALLOWED)


def _check_search(o: dict, c: Checker, prefix: str) -> None:
    if o["method"] not in ("cmaes", "sobol"):
        c.fail(f"{prefix}.method", o["method"], "must be 'cmaes' or 'sobol'")


OBJECTIVE = Section("objective", "what the search minimises (a mean over the training motions)", [
    text("metric", None, "the metric minimised (default tracking_error_integral)"),
    text("maximize", None, "a free parameter maximised instead (guideline 6)"),
], check=_check_objective)

CONSTRAINTS = Section("constraints", "what makes a candidate feasible (Deb's rules: feasible first)", [
    text("static", "guarded", "guarded: the limits the DSM guards; fail_safe: the robot's reflex limits; all"),
    number("max_robot_moving_rate", 0.0, "1", "largest allowed rate of contacts with the robot moving", ge=0.0, le=1.0),
    number("max_energy_over_limit_rate", 0.0, "1", "largest allowed rate of contacts over the ISO/TS 15066 energy",
           ge=0.0, le=1.0),
], check=_check_constraints)

SEARCH = Section("search", "how the free parameters are searched", [
    text("method", "cmaes", "cmaes (CMA-ES) or sobol (space-filling baseline)"),
    integer("population", 16, "candidates", "candidates per generation", ge=2),
    integer("generations", 8, "", "generations", ge=1),
    integer("seed", 0, "", "seed of the search", ge=0),
    integer("refine_steps", 0, "steps", "Adam steps on the gradient from the best feasible candidate", ge=0),
    number("refine_lr", 0.02, "unit-cube units", "Adam step size", gt=0.0, le=1.0),
], check=_check_search)


@dataclasses.dataclass(frozen=True)
class _PeopleOrTrain(Field):
    """``[validation]``: a sampled-people table, or the string ``"train"``; required."""

    def check(self, c: Checker, key: str, value):
        from erg_jax.batch import sweep

        if value == TRAIN:
            return TRAIN
        if not isinstance(value, dict):
            c.fail(key, value, f"must be a table of sampled people {{count, seed, weights}} or {TRAIN!r}")
        return sweep.PEOPLE.validate(value, c, prefix=key)


def _top() -> Section:
    from erg_jax.batch import sweep

    return Section("", "a tuning problem", sweep.HEADER + [
        table("free", None, "knob → { min, max, scale = 'linear'|'log' }: the searched parameters"),
        Field("objective", {}, "section", "", OBJECTIVE.doc, sub=OBJECTIVE),
        Field("constraints", {}, "section", "", CONSTRAINTS.doc, sub=CONSTRAINTS),
        sweep.people("train", "the training motions (absent: the base config's own scenario)"),
        _PeopleOrTrain("validation", None, "table", "", "the validation motions, never seen by the search"),
        section(mismatch_lib.MISMATCH, "model error, one draw per motion (absent: the base config's plant and sensing)"),
        Field("search", {}, "section", "", SEARCH.doc, sub=SEARCH),
        Field("run", {}, "section", "", sweep.RUN.doc, sub=sweep.RUN),
    ])


@dataclasses.dataclass(frozen=True)
class Problem:
    name: str
    source: str
    text: str
    base: pathlib.Path
    overrides: tuple
    free: dict
    objective: str
    static: str
    max_robot_moving_rate: float
    max_energy_rate: float
    train: dict | None
    validation: dict | str | None  # people, or "train" (validated on the training motions)
    method: str
    population: int
    generations: int
    seed: int
    refine_steps: int = 0
    refine_lr: float = 0.02
    maximize: str = ""  # a free parameter to maximise instead of a metric to minimise (guideline 6)
    mismatch: dict | None = None  # checked [mismatch] spec (mismatch.MISMATCH), or None
    chunk: int | None = None  # [run] chunk: rollouts per compiled call (None: as many as fit)

    @property
    def validation_people(self) -> dict | None:
        """The people the chosen setting is validated on."""
        return self.train if self.validation == TRAIN else self.validation


def _raw(base, overrides):
    from erg_jax import config

    return config.apply_overrides(tomllib.loads(pathlib.Path(base).read_text()), list(overrides), str(base))


def loads(text_: str, source: str = "<problem>") -> Problem:
    from erg_jax import config
    from erg_jax.batch import sweep

    v, base, overrides = sweep.read_header(text_, source, _top())
    c = Checker(source)
    overrides = tuple(overrides)
    cfg = config.load(base, list(overrides))
    free = v["free"]
    if not free:
        c.fail("free", free, "must name at least one parameter with { min, max, scale }")
    checked = {}
    raw = _raw(base, overrides)
    for name, spec in free.items():
        key = f"free.{name!r}"
        knobs.check_parameter(c, key, name)
        checked[name] = knobs.check_range(c, key, spec, "free parameters")
        for end in (checked[name]["min"], checked[name]["max"]):  # both ends allowed by the config's own checks
            why = knobs.disallowed(raw, {name: [end]}, str(base))[0]
            if why is not None:
                c.fail(key, spec, f"the end {end} is not allowed: {why}")
    obj = v["objective"]
    maximize = obj["maximize"] or ""
    if maximize and maximize not in checked:
        c.fail("objective.maximize", maximize, f"must be one of the free parameters {sorted(checked)}")
    metric = f"-{maximize}" if maximize else (obj["metric"] or "tracking_error_integral")
    if metric == "time_to_target_mean" and cfg.pose_reference is not None and cfg.pose_reference["kind"] == "plate":
        c.fail("objective.metric", metric, "a moving plate reference has no steps: use tracking_error_integral")
    if v["validation"] is None:
        c.fail("validation", None, "missing: give [validation] (count, seed, weights: people the search never sees) "
               f"or validation = {TRAIN!r} to validate on the training motions (said as such in the results)")
    people = {"train": v["train"]}
    if v["validation"] != TRAIN:
        people["validation"] = v["validation"]
    sweep.check_mismatch(v["mismatch"], people, cfg, c)
    con, search = v["constraints"], v["search"]
    return Problem(
        name=v["name"], source=source, text=text_, base=base, overrides=overrides, free=checked, objective=metric,
        static=con["static"], max_robot_moving_rate=con["max_robot_moving_rate"],
        max_energy_rate=con["max_energy_over_limit_rate"], train=v["train"], validation=v["validation"],
        method=search["method"], population=search["population"], generations=search["generations"],
        seed=search["seed"], refine_steps=search["refine_steps"], refine_lr=search["refine_lr"], maximize=maximize,
        mismatch=v["mismatch"], chunk=v["run"]["chunk"],
    )


def load(path) -> Problem:
    path = pathlib.Path(path)
    if not path.is_file():
        raise ErgJaxError(f"{path}: no such tuning problem")
    return loads(path.read_text(), str(path))


# --------------------------------------------------------------------------- CMA-ES (jit-compiled update)


def cmaes_init(dim: int, mean, sigma: float, popsize: int) -> dict:
    """State of Hansen's CMA-ES (The CMA Evolution Strategy: A Tutorial, 2016) for ``dim`` parameters."""
    import jax.numpy as jnp

    mu = popsize // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w = w / w.sum()
    mueff = 1.0 / np.sum(w**2)
    cc = (4 + mueff / dim) / (dim + 4 + 2 * mueff / dim)
    cs = (mueff + 2) / (dim + mueff + 5)
    c1 = 2 / ((dim + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((dim + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (dim + 1)) - 1) + cs
    chi_n = math.sqrt(dim) * (1 - 1 / (4 * dim) + 1 / (21 * dim**2))
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return dict(mean=f(mean), sigma=f(sigma), cov=jnp.eye(dim), pc=jnp.zeros(dim), ps=jnp.zeros(dim),
                gen=f(0.0), weights=f(w), mueff=f(mueff), cc=f(cc), cs=f(cs), c1=f(c1), cmu=f(cmu),
                damps=f(damps), chi_n=f(chi_n))


def _ask(state, key, popsize):
    import jax
    import jax.numpy as jnp

    evals, evecs = jnp.linalg.eigh(state["cov"])
    b = evecs * jnp.sqrt(jnp.maximum(evals, 1e-20))[None, :]
    z = jax.random.normal(key, (popsize, state["mean"].shape[0]), jnp.float64)
    return state["mean"][None, :] + state["sigma"] * z @ b.T


def _tell(state, x, order):
    import jax.numpy as jnp

    w, mueff, cc, cs, c1, cmu = (state[k] for k in ("weights", "mueff", "cc", "cs", "c1", "cmu"))
    mu = w.shape[0]
    dim = x.shape[1]
    sel = x[order[:mu]]
    old = state["mean"]
    mean = w @ sel
    sigma = state["sigma"]
    evals, evecs = jnp.linalg.eigh(state["cov"])
    inv_sqrt = evecs @ jnp.diag(1.0 / jnp.sqrt(jnp.maximum(evals, 1e-20))) @ evecs.T
    ps = (1 - cs) * state["ps"] + jnp.sqrt(cs * (2 - cs) * mueff) * inv_sqrt @ (mean - old) / sigma
    gen = state["gen"] + 1
    hsig = (jnp.linalg.norm(ps) / jnp.sqrt(1 - (1 - cs) ** (2 * gen)) / state["chi_n"]) < (1.4 + 2 / (dim + 1))
    pc = (1 - cc) * state["pc"] + hsig * jnp.sqrt(cc * (2 - cc) * mueff) * (mean - old) / sigma
    y = (sel - old[None, :]) / sigma
    rank_mu = (y * w[:, None]).T @ y
    cov = ((1 - c1 - cmu) * state["cov"] + c1 * (jnp.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * state["cov"])
           + cmu * rank_mu)
    sigma = sigma * jnp.exp((cs / state["damps"]) * (jnp.linalg.norm(ps) / state["chi_n"] - 1))
    return {**state, "mean": mean, "sigma": sigma, "cov": 0.5 * (cov + cov.T), "pc": pc, "ps": ps, "gen": gen}


def cmaes_step(state, x, order):
    """One CMA-ES update from population ``x`` (λ, d) ranked best first by ``order``."""
    import jax

    return jax.jit(_tell)(state, x, order)


def cmaes_ask(state, key, popsize: int):
    import jax

    return jax.jit(_ask, static_argnums=2)(state, key, popsize)


# --------------------------------------------------------------------------- ranking


def rank(objective: np.ndarray, excess: np.ndarray) -> np.ndarray:
    """Order (best first) by Deb's feasibility rules: feasible (excess == 0) by the
    objective (NaN last), then infeasible by total excess."""
    objective = np.where(np.isfinite(objective), objective, np.inf)
    feasible = excess <= 0.0
    key = np.where(feasible, objective, np.inf)
    return np.lexsort((objective, excess, key, ~feasible))


def _kinds(pb: Problem, guarded: list[str]) -> list[str]:
    return {"all": list(STATIC), "fail_safe": list(FAIL_SAFE)}.get(pb.static, guarded)


def _per_motion(pb: Problem, m: dict, vals: dict) -> np.ndarray:
    """(P, S) objective of each candidate on each motion (minimised)."""
    if pb.maximize:
        return -np.broadcast_to(np.asarray(vals[pb.maximize], np.float64)[:, None], m["contact_count"].shape)
    if pb.objective == "time_to_target_mean":
        ttt = m["time_to_target"]
        with np.errstate(all="ignore"):
            return np.where(np.isnan(ttt).any(axis=-1), np.nan, np.nanmean(ttt, axis=-1))
    return np.asarray(m[pb.objective], np.float64)


def _scores(pb: Problem, m: dict, guarded: list[str], vals: dict, rejected=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Per candidate (P,): mean objective over the motions, total constraint excess, and details.
    ``rejected`` (P,) bool: candidates the base config refuses (not simulated): infinite
    excess, NaN objective and details."""
    kinds = _kinds(pb, guarded)
    static = sum(np.sum(m[k] > 0, axis=1) for k in kinds) if kinds else np.zeros(m["contact_count"].shape[0])
    moving = np.mean(m["contact_robot_moving"] > 0, axis=1)
    energy = np.mean(m["contact_energy_ratio_max"] > 1.0, axis=1)
    nonfinite = np.sum(m["nonfinite"], axis=1)
    excess = (static + nonfinite + np.maximum(moving - pb.max_robot_moving_rate, 0.0)
              + np.maximum(energy - pb.max_energy_rate, 0.0))
    per = _per_motion(pb, m, vals)
    with np.errstate(all="ignore"):
        obj = np.where(np.isnan(per).any(axis=1), np.nan, per.mean(axis=1))
    detail = {"static_violations": static, "robot_moving_rate": moving, "energy_over_limit_rate": energy,
              "min_distance_mean": np.mean(m["min_distance"], axis=1), "min_dsm_mean": np.mean(m["min_dsm"], axis=1)}
    excess = excess.astype(np.float64)
    if rejected is not None and np.any(rejected):
        excess = np.where(rejected, np.inf, excess)
        obj = np.where(rejected, np.nan, obj)
        detail = {k: np.where(rejected, np.nan, np.asarray(v, np.float64)) for k, v in detail.items()}
    return obj, excess, detail


# --------------------------------------------------------------------------- running


def run(pb: Problem, out, *, force: bool = False, quiet: bool = False, backend=None) -> dict:
    """Search, validate the chosen setting on the validation motions, export it.

    ``out`` is written whole: into a temporary folder that replaces an existing one
    (``force``) only when the run completes. Without a feasible candidate nothing is
    exported (no tuned.toml) and ``result["exported"]`` is None."""
    import jax
    import pyarrow as pa
    import pyarrow.parquet as pq

    from erg_jax import config, provenance
    from erg_jax.batch import evaluate, sweep
    from erg_jax.deploy import export

    out = pathlib.Path(out)
    if out.exists() and not force:
        raise ErgJaxError(f"{out}: results folder exists; pass --force to replace it")
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))  # noqa: E731
    cfg = config.load(pb.base, list(pb.overrides))
    base_ex = config.build(cfg, backend=backend)
    ex, tracks, keys = config.sample_people(base_ex, pb.train)
    draws = sweep.mismatch_draws(pb.mismatch, pb.train, ex.t_erg)  # one per training motion
    if draws is not None and keys is None:  # the evaluator's default keys, also for the gradient path
        keys = jax.vmap(jax.random.key)(jax.numpy.arange(pb.mismatch["count"]))
    n_train = 1 if keys is None else keys.shape[0]
    guarded = guarded_by(cfg.erg["dsm"])
    names = list(pb.free)
    dim = len(names)
    base_vals = {n: knobs.knob_value(cfg, n) for n in names}
    raw = _raw(pb.base, pb.overrides)
    rows, t0 = [], time.perf_counter()
    best = None

    def evaluate_population(u, gen):
        nonlocal best
        u = np.asarray(u, np.float64)
        vals = knobs.from_unit(pb.free, u)
        why = knobs.disallowed(raw, vals, str(pb.base))
        rejected = np.array([w is not None for w in why])
        if rejected.all():  # nothing to simulate
            obj, excess = np.full(len(why), np.nan), np.full(len(why), np.inf)
            detail = {k: obj for k in ("static_violations", "robot_moving_rate", "energy_over_limit_rate",
                                       "min_distance_mean", "min_dsm_mean")}
        else:
            # a refused candidate is simulated as the base setting (same compiled shape), then ranked infeasible
            sim = {n: np.where(rejected, base_vals[n], v) for n, v in vals.items()}
            params = evaluate.stack_params(ex.params, {knobs.knob_field(n): v for n, v in sim.items()})
            m = evaluate.evaluate(ex, params, tracks, keys, mismatch=draws, chunk=pb.chunk)
            obj, excess, detail = _scores(pb, m, guarded, vals, rejected)
        for i in range(u.shape[0]):
            row = {"generation": gen, "candidate": len(rows), **{n: float(vals[n][i]) for n in names},
                   "objective": float(obj[i]), "constraint_excess": float(excess[i]), "feasible": bool(excess[i] <= 0),
                   **{k: float(v[i]) for k, v in detail.items()},
                   "rejected": "" if why[i] is None else f"not allowed by the base config: {why[i]}"}
            rows.append(row)
            if row["feasible"] and np.isfinite(row["objective"]) and (best is None or row["objective"] < best["objective"]):
                best = row
        so_far = "none" if best is None else f"{best['objective']:.4f}"
        say(f"  generation {gen + 1}: {int((excess <= 0).sum())}/{u.shape[0]} feasible"
            + (f" ({int(rejected.sum())} refused by the base config)" if rejected.any() else "")
            + f"; best feasible {pb.objective} so far: {so_far} ({time.perf_counter() - t0:.0f} s)")
        return obj, excess

    say(f"erg-jax tune {pb.name}: {pb.method}, {pb.generations} x {pb.population} candidates x "
        f"{n_train} training scenarios" + ("" if draws is None else f" (each with its draw of {', '.join(draws)})")
        + f"; objective mean {pb.objective}")
    if pb.method == "sobol":
        u_all = sweep.unit_points("sobol", pb.population * pb.generations, dim, pb.seed)
        for g in range(pb.generations):
            evaluate_population(u_all[g * pb.population:(g + 1) * pb.population], g)
    else:
        start = knobs.to_unit(pb.free, {n: np.asarray([base_vals[n]]) for n in names})[0]
        state = cmaes_init(dim, np.clip(start, 0.05, 0.95), 0.25, pb.population)
        key = jax.random.key(pb.seed)
        for g in range(pb.generations):
            key, sub = jax.random.split(key)
            x = np.asarray(cmaes_ask(state, sub, pb.population))
            obj, excess = evaluate_population(np.clip(x, 0.0, 1.0), g)
            # a point outside the cube is ranked as its clipped twin plus its distance outside
            outside = np.abs(x - np.clip(x, 0.0, 1.0)).sum(axis=1)
            order = rank(obj + outside, excess)
            state = cmaes_step(state, np.asarray(x), np.asarray(order))

    refinement = None
    if pb.refine_steps and best is not None:
        refinement = _refine(pb, ex, tracks, keys, names, best, evaluate_population, say, draws)
    result = {"problem": pb.name, "problem_file": pb.source, "objective": pb.objective, "method": pb.method,
              "evaluated": len(rows), "feasible": sum(r["feasible"] for r in rows),
              "search_seconds": time.perf_counter() - t0, "best_on_training": best, "refinement": refinement,
              "validation_set": _validation_label(pb), "mismatch": _mismatch_record(pb), "exported": None}
    with files.replace_folder(out) as tmp:
        table = {k: [r[k] for r in rows] for k in rows[0]}
        files.write_with(tmp / "candidates.parquet", lambda fh: pq.write_table(pa.table(table), fh))
        _pareto(tmp, rows, pb.objective)
        if best is None:
            say(f"  no feasible candidate among {len(rows)}: nothing exported")
        else:
            chosen = {n: best[n] for n in names}
            result["validation"] = _validate(pb, cfg, base_ex, chosen, guarded)
            tuned = config.load(pb.base, list(pb.overrides) + knobs.knob_overrides(cfg, chosen))
            export.export(tuned.controller, tmp / "tuned.toml", {
                "tuning_problem": pb.source, "method": pb.method, "search_seed": pb.seed,
                "train": json.dumps(pb.train), "validation_set": result["validation_set"],
                "validation": json.dumps(result["validation"]), "mismatch": json.dumps(result["mismatch"]),
                "git": json.dumps(provenance.git_commit()), "date": provenance.now_utc()})
            result["exported"] = "tuned.toml"
        files.write_json(tmp / "best.json", result, default=float)
        files.write_json(tmp / "manifest.json", {
            "command": "erg-jax tune", "problem": pb.text, "mismatch": result["mismatch"],
            "versions": provenance.versions(),
            "git": provenance.git_commit(), "device": provenance.device_info(), "date": provenance.now_utc()},
            default=str)
    say(f"  wrote {out}/ (candidates.parquet, pareto.csv/png, best.json, "
        + ("tuned.toml, " if result["exported"] else "") + "manifest.json)")
    return result


def _mismatch_record(pb: Problem) -> dict | None:
    """What best.json and the manifest say of the model error: the checked spec and the
    draws' streams (training: the training seed; validation: the validation seed, or the
    training one where validation = "train"; 0 without people)."""
    if pb.mismatch is None:
        return None
    stream = lambda p: 0 if p is None else p["seed"]  # noqa: E731
    return {"spec": pb.mismatch, "train_stream": stream(pb.train), "validation_stream": stream(pb.validation_people)}


def _validation_label(pb: Problem) -> str:
    if pb.validation == TRAIN:
        return f"train: the training motions {json.dumps(pb.train)} (validation = 'train'; not an unseen set)"
    return json.dumps(pb.validation)


def _smooth_objective(pb, ex, tracks, keys, names, draws=None):
    """Mean training objective as a differentiable function of the unit-cube point, over
    the training scenarios: each with its motion (``tracks``), key and drawn model error
    (``draws``: name → (S,) values, or None), as the batched evaluator runs them."""
    import jax
    import jax.numpy as jnp

    from erg_jax.batch import evaluate
    from erg_jax.sim import metrics, rollout as simulate

    setup = ex.shape if tracks is None else dataclasses.replace(ex.shape, moving_obstacles=True)
    lo = jnp.asarray([float(pb.free[n]["min"]) for n in names])
    hi = jnp.asarray([float(pb.free[n]["max"]) for n in names])
    log = jnp.asarray([pb.free[n].get("scale") == "log" for n in names])
    bm, el = jnp.asarray(ex.body_mass, ex.dtype), jnp.asarray(ex.energy_limit, ex.dtype)
    values = {k: jnp.asarray(np.asarray(v, np.float64)) for k, v in (draws or {}).items()}
    robot_cfg = evaluate.true_robot(ex) if values else None

    def f(u):
        u = jnp.clip(u, 0.0, 1.0)
        v = jnp.where(log, jnp.exp(jnp.log(lo) + u * (jnp.log(hi) - jnp.log(lo))), lo + u * (hi - lo))
        p = evaluate.set_params(ex.params, {knobs.knob_field(n): v[j] for j, n in enumerate(names)})

        def one(s, key):
            sc = evaluate.world_of(ex, tracks, values, robot_cfg, s)
            rec = simulate.rollout(p, sc, key, setup)
            return metrics.summarize(rec, jnp.asarray(ex.ref_start), ex.config.metrics["target_tolerance"], ex.t_erg,
                                     bm, el, ex.config.metrics["moving_threshold"])[pb.objective]

        if keys is None:  # the base scenario alone
            return one(0, jax.random.key(0))
        return jnp.mean(jax.vmap(one)(jnp.arange(keys.shape[0]), keys))

    return f


def _differentiable(ex):
    """The experiment with its Pallas kernels (no derivatives pass through them) replaced by
    the element-wise forms they run: the same law and plant step, the same values."""
    shape = ex.shape
    if shape.structure.kernel:
        shape = dataclasses.replace(shape, structure=dataclasses.replace(shape.structure, kernel=False,
                                                                         elementwise=True))
    if shape.physics_form == "kernel":
        shape = dataclasses.replace(shape, physics_form="elementwise")
    return dataclasses.replace(ex, shape=shape)


def _refine(pb, ex, tracks, keys, names, best, evaluate_population, say, draws=None) -> dict:
    """Adam (optax) on the mean training objective from the best feasible candidate;
    every step is re-evaluated by the batched evaluator and only a feasible, better
    point replaces the best (feasibility first, as in the search)."""
    import jax
    import jax.numpy as jnp
    import optax

    if pb.maximize:
        return {"skipped": f"the objective is the free parameter {pb.maximize} itself: nothing to follow"}
    if pb.objective in ("time_to_target", "time_to_target_mean", "contact_count", "contact_robot_moving"):
        return {"skipped": f"{pb.objective} is piecewise constant: no informative gradient"}
    ex = _differentiable(ex)
    f = _smooth_objective(pb, ex, tracks, keys, names, draws)
    grad = jax.jit(jax.value_and_grad(f))
    u = jnp.asarray(knobs.to_unit(pb.free, {n: np.asarray([best[n]]) for n in names})[0])
    opt = optax.adam(pb.refine_lr)
    state = opt.init(u)
    start = dict(best)
    steps = []
    current = best["objective"]
    for i in range(pb.refine_steps):
        value, g = grad(u)
        if not np.all(np.isfinite(np.asarray(g))):
            steps.append({"step": i, "gradient": "non-finite"})
            break
        upd, state = opt.update(g, state)
        u = jnp.clip(optax.apply_updates(u, upd), 0.0, 1.0)
        obj, excess = evaluate_population(np.asarray(u)[None, :], pb.generations + i)
        steps.append({"step": i, "objective_before": float(value), "gradient_norm": float(jnp.linalg.norm(g)),
                      "objective": float(obj[0]), "feasible": bool(excess[0] <= 0)})
        if excess[0] <= 0 and obj[0] < current:
            current = float(obj[0])
    helped = current < start["objective"]
    say(f"  gradient refinement: {pb.refine_steps} Adam steps, objective {start['objective']:.4f} -> "
        f"{current:.4f} ({'helped' if helped else 'did not help'})")
    return {"start_objective": start["objective"], "final_best_objective": current, "helped": helped, "steps": steps}


def _validate(pb, cfg, base_ex, chosen: dict, guarded) -> dict:
    """The chosen setting and the base (hand-tuned) setting on the validation motions
    (the training ones where ``validation = "train"``, said in ``validated_on``)."""
    from erg_jax import config
    from erg_jax.batch import evaluate, sweep

    ex, tracks, keys = config.sample_people(base_ex, pb.validation_people)
    draws = sweep.mismatch_draws(pb.mismatch, pb.validation_people, ex.t_erg)  # one per validation motion
    base_vals = {n: knobs.knob_value(cfg, n) for n in chosen}
    params = evaluate.stack_params(ex.params, {knobs.knob_field(n): [base_vals[n], chosen[n]] for n in chosen})
    m = evaluate.evaluate(ex, params, tracks, keys, mismatch=draws, chunk=pb.chunk)
    vals = {n: np.asarray([base_vals[n], chosen[n]]) for n in chosen}
    obj, excess, detail = _scores(pb, m, guarded, vals)
    per_all = _per_motion(pb, m, vals)
    out = {"validated_on": _validation_label(pb)}
    if draws is not None:
        out["mismatch"] = {"stream": _mismatch_record(pb)["validation_stream"], "drawn": list(draws),
                           "scenarios": int(m["contact_count"].shape[1])}
    for i, label in enumerate(("base", "tuned")):
        n = m["contact_count"].shape[1]
        static_any = np.zeros(n, bool)
        for k in _kinds(pb, guarded):
            static_any |= m[k][i] > 0
        objective = stats.mean(per_all[i])
        out[label] = {
            "parameters": base_vals if label == "base" else chosen,
            "objective_mean": float(obj[i]),  # NaN if any motion has no value (e.g. never settled)
            "objective_ci95": objective["ci95"],
            "objective_n": objective["n"],
            "static_violation": stats.rate_of(static_any),
            "robot_moving_contact": stats.rate_of(m["contact_robot_moving"][i] > 0),
            "energy_over_limit": stats.rate_of(m["contact_energy_ratio_max"][i] > 1.0),
            "contact": stats.rate_of(m["contact_count"][i] > 0),
            "min_distance_mean": float(np.mean(m["min_distance"][i])),
            "feasible": bool(excess[i] <= 0),
        }
    b, t = out["base"]["objective_mean"], out["tuned"]["objective_mean"]
    ok = np.isfinite(b) and np.isfinite(t) and b != 0 and not pb.maximize  # a knob's own value is no improvement
    out["improvement"] = float((b - t) / abs(b)) if ok else None
    return out


def revalidate(folder, pb: Problem | None = None, *, quiet: bool = False, backend=None) -> dict:
    """Measure a tuning result's chosen setting and the base setting on validation motions
    again, with this version of erg_jax (after a change of the metrics or the statistics),
    without repeating the search. The chosen setting is ``folder``'s (``best.json``); the
    problem (base config, validation motions, constraints, objective) is ``pb``, by
    default the one in the folder's manifest with paths relative to its recorded problem
    file. ``pb`` must free the same knobs. Rewrites ``best.json``'s ``validation`` (with
    ``revalidated``: date, versions, commit, problem file) and the validation in
    ``tuned.toml``'s provenance."""
    import tomllib

    from erg_jax import config, provenance
    from erg_jax.batch import store
    from erg_jax.deploy import export

    folder = pathlib.Path(folder)
    man = store.manifest(folder, "erg-jax tune")
    best_path = folder / "best.json"
    if not best_path.is_file() or not (folder / "tuned.toml").is_file():
        raise ErgJaxError(f"{folder}: no best.json and tuned.toml: a tuning run without a feasible candidate has "
                          f"nothing to revalidate")
    result = json.loads(best_path.read_text())
    if pb is None:
        pb = loads(man["problem"], result["problem_file"])
    tuned_knobs = sorted(k for k in result["best_on_training"] if "." in k)
    if sorted(pb.free) != tuned_knobs:
        raise ErgJaxError(f"{pb.source}: frees {sorted(pb.free)}, but {folder} tuned {tuned_knobs}")
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))  # noqa: E731
    cfg = config.load(pb.base, list(pb.overrides))
    base_ex = config.build(cfg, backend=backend)
    chosen = {n: float(result["best_on_training"][n]) for n in pb.free}
    say(f"erg-jax tune --revalidate {folder}: the base and the chosen setting on the validation motions "
        f"{_validation_label(pb)} of {pb.source}")
    validation = _validate(pb, cfg, base_ex, chosen, guarded_by(cfg.erg["dsm"]))
    stamp = {"date": provenance.now_utc(), "versions": provenance.versions(), "git": provenance.git_commit(),
             "problem_file": pb.source}
    result.update(validation=validation, validation_set=_validation_label(pb), mismatch=_mismatch_record(pb),
                  revalidated=stamp)
    prov = tomllib.loads((folder / "tuned.toml").read_text()).get("provenance", {})
    prov.update(validation=json.dumps(validation), validation_set=_validation_label(pb),
                revalidated=json.dumps(stamp))
    tuned = config.load(pb.base, list(pb.overrides) + knobs.knob_overrides(cfg, chosen))
    export.export(tuned.controller, folder / "tuned.toml", prov)
    files.write_json(best_path, result, default=float)
    return result


def _pareto(out: pathlib.Path, rows: list[dict], objective: str) -> None:
    """Feasible candidates not beaten on both the objective and the safety margin: the
    mean minimum distance to the people, or, where there are none (obstacle-free
    problems), the mean smallest DSM Δ (how close the predictions came to a limit)."""
    safety = "min_distance_mean" if any(np.isfinite(r["min_distance_mean"]) for r in rows) else "min_dsm_mean"
    feas = [r for r in rows if r["feasible"] and np.isfinite(r["objective"])]
    front = []
    for r in sorted(feas, key=lambda r: r["objective"]):
        if not front or r[safety] > front[-1][safety]:
            front.append(r)
    keys = list(rows[0])
    with open(out / "pareto.csv", "w") as fh:
        fh.write(",".join(keys) + "\n")
        for r in front:
            fh.write(",".join(str(r[k]) for k in keys) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # a maximised knob is minimised as its negative: plot it as itself
    sign, xlabel = (-1.0, f"{objective[1:]} (maximised)") if objective.startswith("-") else (1.0, f"mean {objective}")
    fig, ax = plt.subplots(figsize=(5, 3.6))
    inf = [r for r in rows if not r["feasible"]]
    if inf:
        ax.scatter([sign * r["objective"] for r in inf], [r[safety] for r in inf], s=8, c="0.7", label="infeasible")
    ax.scatter([sign * r["objective"] for r in feas], [r[safety] for r in feas], s=10, label="feasible")
    ax.plot([sign * r["objective"] for r in front], [r[safety] for r in front], "r.-", label="Pareto front")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mean minimum distance (m)" if safety == "min_distance_mean" else "mean smallest DSM Δ")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "pareto.png", dpi=110)
    plt.close(fig)
