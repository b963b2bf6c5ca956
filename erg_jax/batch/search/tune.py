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
    max_seconds = 0                            # stop after the generation that passes it (0: no limit)
    seed = 0
    refine_steps = 0                           # Adam steps (optax) on the gradient afterwards
    refine_lr = 0.02                           # in unit-cube units
    [run]                                      # optional
    chunk = 128                                # rollouts per compiled call (default: as many as fit)

The header and the sampled-people tables are those of sweep files
(:data:`erg_jax.batch.sections.HEADER`, :data:`erg_jax.batch.sections.PEOPLE`).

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

CMA-ES (:mod:`erg_jax.batch.cmaes`: the ``cmaes`` library, Hansen's update with
bounds) works on the unit cube of the free parameters (log-scaled where asked); each
generation's whole population is one batched :func:`erg_jax.batch.evaluate.evaluate`
call, ranked by Deb's rules (:func:`erg_jax.batch.ranking.rank`). Sobol is the space-filling baseline with the same budget. With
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

import json
import pathlib
import shutil
import time

import numpy as np

from erg_jax import files
from erg_jax.batch import cmaes, cube, knobs, ranking, sections, stats
from erg_jax.batch.search import refine
from erg_jax.batch.results import store
from erg_jax.batch.search.problem import TRAIN, Problem, load, loads, raw_base
from erg_jax.batch.limits import guarded as guarded_by
from erg_jax.errors import ErgJaxError
from erg_jax.output import printer

__all__ = ["revalidate", "Problem", "load", "loads", "run", "TRAIN", "checkpoint_path", "CHECKPOINT_FORMAT"]

#: the layout of a checkpoint's state.json (a checkpoint of another format is refused)
CHECKPOINT_FORMAT = 1


def checkpoint_path(out) -> pathlib.Path:
    """The folder an unfinished run of ``out`` keeps its checkpoint in: ``<out>.partial/``
    (beside ``out``, which is written whole only at the end)."""
    out = pathlib.Path(out)
    return out.with_name(out.name + ".partial")

# --------------------------------------------------------------------------- running


def run(pb: Problem, out, *, force: bool = False, resume: bool = False, quiet: bool = False, backend=None) -> dict:
    """Search, validate the chosen setting on the validation motions, export it.

    ``out`` is written whole: into a temporary folder that replaces an existing one
    (``force``) only when the run completes. Without a feasible candidate nothing is
    exported (no tuned.toml) and ``result["exported"]`` is None.

    Nothing is lost when a run is interrupted: after every generation the search's state
    (every candidate's row, the racing tuner's hard people and records, the seconds spent) is
    written to :func:`checkpoint_path` (``<out>.partial/state.json``), which the finished
    run removes. ``resume`` completes such a run: the finished generations are not evaluated
    again; CMA-ES is replayed from its seed with their stored rankings (each replayed
    generation must draw exactly its stored candidates, else the resume is refused), and the
    search goes on from the next, so a resumed run writes what an uninterrupted one would
    have. The refinement, validation and estimate after the search are run again. A search
    that ``max_seconds`` (this call's search time) stopped with generations left keeps its
    checkpoint after writing ``out``, so ``resume`` searches on from the next generation."""
    import jax
    import pyarrow as pa
    import pyarrow.parquet as pq

    from erg_jax import config, provenance
    from erg_jax.batch import evaluate
    from erg_jax.deploy import export

    out = pathlib.Path(out)
    partial = checkpoint_path(out)
    if resume and force:
        raise ErgJaxError("tune: --resume completes an interrupted run and --force starts again: give one of them")
    if not resume and out.exists() and not force:
        raise ErgJaxError(f"{out}: results folder exists; pass --force to replace it")
    if not resume and partial.exists() and not force:
        raise ErgJaxError(f"{partial}: an interrupted run of this folder left its checkpoint; pass --resume to "
                          "complete it, or --force to start again")
    say = printer(quiet)
    cfg = config.load(pb.base, list(pb.overrides))
    resolved = json.dumps(cfg.as_dict(), sort_keys=True, default=str)
    state = _load_checkpoint(partial, pb, resolved) if resume else None
    if not resume and partial.exists():
        shutil.rmtree(partial)
    base_ex = config.experiment(cfg, backend)
    ex, tracks, keys = config.sample_people(base_ex, pb.train)
    draws = sections.mismatch_draws(pb.mismatch, pb.train, ex.t_erg)  # one per training motion
    if draws is not None and keys is None:  # the evaluator's default keys, also for the gradient path
        keys = jax.vmap(jax.random.key)(jax.numpy.arange(pb.mismatch["count"]))
    n_train = 1 if keys is None else keys.shape[0]
    guarded = guarded_by(cfg.erg["dsm"])
    names = list(pb.free)
    dim = len(names)
    base_vals = {n: knobs.knob_value(cfg, n) for n in names}
    raw = raw_base(pb.base, pb.overrides)
    rows, t0 = [], time.perf_counter()
    t_call = t0  # max_seconds counts this call's search: a resumed run gets it again
    best = None
    race = _Race(pb, cfg, ex, keys, guarded, backend) if pb.racing else None
    done, complete, stored_u = 0, False, []
    if state is not None:  # the finished generations, as they were
        rows, stored_u, done, complete = state["rows"], state["u"], state["generations_done"], state["search_complete"]
        t0 -= state["seconds"]
        for row in rows:
            if row["feasible"] and np.isfinite(row["objective"]) and (best is None or row["objective"] < best["objective"]):
                best = row
        if race is not None:
            race.restore(state["race"])
        say(f"erg-jax tune {pb.name}: resuming {partial}/ after generation {done} ({len(rows)} candidates kept"
            + (", the search complete" if complete else "") + ")")

    def checkpoint(u, gen, search_complete=False):  # after generation gen: what a resume needs
        if u is not None:
            stored_u.append(np.asarray(u, np.float64).tolist())
        files.write_json(partial / "state.json", {
            "format": CHECKPOINT_FORMAT, "command": "erg-jax tune", "problem": pb.text, "resolved_base": resolved,
            "generations_done": gen + 1, "search_complete": search_complete, "seconds": time.perf_counter() - t0,
            "u": stored_u, "rows": rows, "race": None if race is None else race.state()}, default=float)

    def replayed(g):  # generation g's stored objective and excess, in candidate order
        got = [r for r in rows if r["generation"] == g]
        return np.array([r["objective"] for r in got]), np.array([r["constraint_excess"] for r in got])

    def last_generation(g):  # no generation follows g: the planned last, or past the time limit
        return g >= pb.generations - 1 or bool(pb.max_seconds and time.perf_counter() - t_call > pb.max_seconds)

    def evaluate_population(u, gen):
        nonlocal best
        u = np.asarray(u, np.float64)
        vals = knobs.from_unit(pb.free, u)
        why = knobs.disallowed(raw, vals, str(pb.base))
        rejected = np.array([w is not None for w in why])
        if rejected.all():  # nothing to simulate
            obj, excess = np.full(len(why), np.nan), np.full(len(why), np.inf)
            detail = {k: obj for k in (ranking.DETAILS if race is None else race.DETAILS)}
        else:
            # a refused candidate is simulated as the base setting (same compiled shape), then ranked infeasible
            sim = {n: np.where(rejected, base_vals[n], v) for n, v in vals.items()}
            params = evaluate.stack_params(ex.params, {knobs.knob_field(n): v for n, v in sim.items()})
            if race is not None:
                obj, excess, detail = race.generation(params, vals, rejected)
            else:
                m = evaluate.evaluate(ex, params, tracks, keys, mismatch=draws, chunk=pb.chunk)
                obj, excess, detail = ranking.scores(m, pb.constraints(guarded), pb.objective, vals, rejected)
        for i in range(u.shape[0]):
            row = {"generation": gen, "candidate": len(rows), **{n: float(vals[n][i]) for n in names},
                   "objective": float(obj[i]), "constraint_excess": float(excess[i]), "feasible": bool(excess[i] <= 0),
                   **{k: float(v[i]) for k, v in detail.items()},
                   "rejected": "" if why[i] is None else f"not allowed by the base config: {why[i]}"}
            rows.append(row)
            if row["feasible"] and np.isfinite(row["objective"]) and (best is None or row["objective"] < best["objective"]):
                best = row
        so_far = "none" if best is None else f"{best['objective']:.4f}"
        say(f"  generation {gen + 1}: {int((excess <= 0).sum())}/{u.shape[0]} " + ("feasible" if race is None else
            f"certified feasible ({race.last_rollouts} rollouts, {race.hard} hard people)")
            + (f" ({int(rejected.sum())} refused by the base config)" if rejected.any() else "")
            + f"; best feasible {pb.objective} so far: {so_far} ({time.perf_counter() - t0:.0f} s)")
        if race is not None and best is not None and pb.adversary and not last_generation(gen):
            found = race.adversary({n: best[n] for n in names}, gen)
            say(f"    adversary: {found['rollouts']} rollouts against the best, {found['harmed']} harmed; its "
                f"{found['kept']} worst join the hard people (now {race.hard})")
        return obj, excess

    say(f"erg-jax tune {pb.name}: {pb.method}, {pb.generations} x {pb.population} candidates x "
        f"{n_train} training scenarios" + ("" if draws is None else f" (each with its draw of {', '.join(draws)})")
        + f"; objective mean {pb.objective}")
    def out_of_time(g):  # after generation g: the time limit passed with generations left
        if last_generation(g) and g < pb.generations - 1:
            say(f"  search stopped after generation {g + 1} of {pb.generations}: past max_seconds = {pb.max_seconds:g}; "
                f"its checkpoint stays in {partial}/ (--resume searches on from generation {g + 2})")
            return True
        return False

    if complete:
        pass  # the search had ended: its rows are all that follows needs
    elif pb.method == "sobol":
        u_all = cube.points("sobol", pb.population * pb.generations, dim, pb.seed)
        for g in range(done, pb.generations):
            u = u_all[g * pb.population:(g + 1) * pb.population]
            evaluate_population(u, g)
            checkpoint(u, g)
            if out_of_time(g):
                break
    else:
        start = knobs.to_unit(pb.free, {n: np.asarray([base_vals[n]]) for n in names})[0]
        search = cmaes.Search(dim, np.clip(start, 0.05, 0.95), 0.25, pb.population, pb.seed)
        for g in range(pb.generations):
            x = search.ask()  # inside the cube: the library resamples (bounds)
            if g < done:  # replayed: the same seed and rankings must draw the same candidates
                if not np.array_equal(x, np.asarray(stored_u[g])):
                    raise ErgJaxError(f"tune --resume: CMA-ES drew other candidates for generation {g + 1} than "
                                      f"{partial}/state.json holds ({cmaes.ENGINE}); start again with --force")
                search.tell(x, ranking.rank(*replayed(g)))
                continue
            obj, excess = evaluate_population(x, g)
            search.tell(x, ranking.rank(obj, excess))
            checkpoint(x, g)
            if out_of_time(g):
                break
    generations_run = 1 + max(r["generation"] for r in rows) if rows else 0
    # stopped by the time limit with generations left, the search is not complete: its checkpoint stays after the
    # results are written, so that --resume can search on (another max_seconds) and validate again
    extendable = generations_run < pb.generations
    if not complete and rows and not extendable:
        checkpoint(None, generations_run - 1, search_complete=True)

    refinement = None
    if pb.refine_steps and best is not None:
        refinement = refine.refine(pb, ex, tracks, keys, names, best, evaluate_population, say, draws)
    result = {"problem": pb.name, "problem_file": pb.source, "objective": pb.objective, "method": pb.method,
              "evaluated": len(rows), "feasible": sum(r["feasible"] for r in rows),
              "search_seconds": time.perf_counter() - t0,
              "generations": {"run": generations_run, "planned": pb.generations,
                              "stopped": "max_seconds" if generations_run < pb.generations else "completed"},
              "best_on_training": best, "refinement": refinement,
              "validation_set": _validation_label(pb), "mismatch": _mismatch_record(pb), "exported": None}
    if race is not None:
        result["racing"] = race.record()
    with files.replace_folder(out) as tmp:
        table = {k: [r[k] for r in rows] for k in rows[0]}
        files.write_with(tmp / "candidates.parquet", lambda fh: pq.write_table(pa.table(table), fh))
        _pareto(tmp, rows, pb.objective)
        if best is None:
            say(f"  no feasible candidate among {len(rows)}: nothing exported")
        else:
            chosen = {n: best[n] for n in names}
            result["validation"] = _validate(pb, cfg, base_ex, chosen, guarded)
            if pb.estimate is not None:
                result["estimate"] = _estimate(pb, cfg, ex, chosen, guarded, backend, say)
            tuned = config.load(pb.base, list(pb.overrides) + knobs.knob_overrides(cfg, chosen))
            export.export(tuned.controller, tmp / "tuned.toml", {
                "tuning_problem": pb.source, "method": pb.method, "search_seed": pb.seed,
                "train": json.dumps(pb.train), "validation_set": result["validation_set"],
                "validation": json.dumps(result["validation"]), "mismatch": json.dumps(result["mismatch"]),
                **({"racing": json.dumps({k: v for k, v in result["racing"].items() if k != "generations"})}
                   if race is not None else {}),
                **({"estimate": json.dumps({k: v for k, v in result["estimate"].items() if k != "stages"})}
                   if "estimate" in result else {}),
                "git": json.dumps(provenance.git_commit()), "date": provenance.now_utc()})
            result["exported"] = "tuned.toml"
        files.write_json(tmp / "best.json", result, default=float)
        files.write_json(tmp / "manifest.json", {
            "command": "erg-jax tune", "problem": pb.text, "mismatch": result["mismatch"], **provenance.stamp()},
            default=str)
    if partial.exists() and not extendable:
        shutil.rmtree(partial)
    say(f"  wrote {out}/ (candidates.parquet, pareto.csv/png, best.json, "
        + ("tuned.toml, " if result["exported"] else "") + "manifest.json)"
        + (f"; {partial}/ kept: --resume searches on" if extendable else ""))
    return result


def _load_checkpoint(partial: pathlib.Path, pb: Problem, resolved: str) -> dict:
    """The state.json of an interrupted run, checked to be this problem's on this base config."""
    path = partial / "state.json"
    if not path.is_file():
        raise ErgJaxError(f"tune --resume: {path} does not exist: no interrupted run of this folder to complete")
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ErgJaxError(f"tune --resume: {path} cannot be read ({err}); start again with --force") from None
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ErgJaxError(f"tune --resume: {path} has format {state.get('format')!r}, this erg-jax reads "
                          f"{CHECKPOINT_FORMAT}; start again with --force")
    for key, now, what in (("problem", pb.text, "tuning problem"), ("resolved_base", resolved, "base config (resolved)")):
        if state.get(key) != now:
            raise ErgJaxError(f"tune --resume: {path} was written for another {what} than this one; "
                              "start again with --force, or give the problem it was run with")
    return state


class _Race:
    """A racing tuner's state: the training people as cube points (:mod:`erg_jax.batch.adversary.people`),
    the hard people an adversary added, and each generation's race (:mod:`erg_jax.batch.search.racing`)."""

    DETAILS = ("scenarios_seen", "static_upper95", "robot_moving_upper95", "energy_upper95", "min_distance_mean",
               "min_dsm_mean")

    def __init__(self, pb, cfg, ex, keys, guarded, backend):
        import jax

        from erg_jax.batch.adversary import people

        self.pb, self.ex, self.guarded = pb, ex, guarded
        self.space = people.space(cfg, weights=pb.train["weights"], mismatch=pb.mismatch, backend=backend)
        self.train = self.space.points(pb.train["count"], pb.train["seed"])
        self.train_keys = np.asarray(jax.random.key_data(keys))  # the training people's own rollout keys
        self.hard_u = np.zeros((0, self.space.dim))
        self.hard_keys = np.zeros((0,) + self.train_keys.shape[1:], self.train_keys.dtype)
        self.rates = pb.rates(guarded)
        self.generations, self.last_rollouts, self.adversaries = [], 0, []
        self._pool = None

    @property
    def hard(self) -> int:
        return int(self.hard_u.shape[0])

    def generation(self, params, vals, rejected):
        """(objective, excess, detail) of a generation, raced: Deb's ranking of them is the race's
        outcome (certified feasible first by the objective, then the uncertified finishers, then
        those put out as worse, then the infeasible; later out before earlier)."""
        import jax

        from erg_jax.batch.adversary import people
        from erg_jax.batch.search import racing

        allowed = np.flatnonzero(~rejected)
        if self._pool is None or self._pool[0] != self.hard:  # one pool (one compiled function) per hard set
            u_all = np.concatenate([self.hard_u, self.train])
            key_all = np.concatenate([self.hard_keys, self.train_keys])
            self._pool = (self.hard, people.pool(self.space, u_all, jax.random.wrap_key_data(key_all)), u_all.shape[0])
        pairs, total = self._pool[1], self._pool[2]

        def evaluate(cands, lo, hi):
            p = np.repeat(allowed[np.asarray(cands)], hi - lo)
            s_ = np.tile(np.arange(lo, hi), len(cands))
            m = pairs(params, p, s_, self.pb.chunk)
            return {k: v.reshape((len(cands), hi - lo) + v.shape[1:]) for k, v in m.items()}

        sub_vals = {k: np.asarray(v)[allowed] for k, v in vals.items()}
        r = racing.race(len(allowed), total, evaluate, self.pb.objective, self.rates,
                        start=min(self.pb.race_start, self.train.shape[0]), hard=self.hard, values=sub_vals)
        self.last_rollouts = r.rollouts
        n = len(rejected)
        obj = np.full(n, np.nan)
        excess = np.full(n, np.inf)
        detail = {k: np.full(n, np.nan) for k in self.DETAILS}
        for j, i in enumerate(allowed):
            st, b = r.status[j], r.bounds[j]
            obj[i] = r.objective[j]
            seen = r.seen[j] / total
            over = sum(max(0.0, b[k]["upper95"] - b[k]["max"]) for k in racing.RATES) if b else 0.0
            excess[i] = {"certified feasible": 0.0, "not certified": 1.0 + over, "out: worse": 3.0 - seen,
                         "out: infeasible": 5.0 - seen}[st]
            detail["scenarios_seen"][i] = r.seen[j]
            for k in racing.RATES:
                detail[f"{k}_upper95"][i] = b[k]["upper95"] if b else np.nan
            m = r.metrics[j]
            if m:
                detail["min_distance_mean"][i] = float(np.mean(m["min_distance"]))
                detail["min_dsm_mean"][i] = float(np.mean(m["min_dsm"]))
        self.generations.append({"rollouts": r.rollouts, "scenarios": total, "hard": self.hard,
                                 "status": {str(int(i)): r.status[j] for j, i in enumerate(allowed)},
                                 "rounds": r.rounds})
        return obj, excess, detail

    def adversary(self, chosen: dict, gen: int) -> dict:
        """CMA-ES over the people × model-error cube against the setting ``chosen`` (knob →
        value), ``pb.adversary`` rollouts; its ``adversary_keep`` lowest harm scores join the hard
        people (never to be harmed by a later candidate)."""
        import jax

        from erg_jax.batch import cmaes, evaluate, knobs
        from erg_jax.batch.adversary import falsify, people

        pb, space = self.pb, self.space
        params = evaluate.stack_params(self.ex.params, {knobs.knob_field(n): np.asarray([v]) for n, v in chosen.items()})
        lam = min(cmaes.default_population(space.dim), pb.adversary)
        search = cmaes.Search(space.dim, np.full(space.dim, 0.5), falsify.SIGMA0, lam, pb.seed * 1000 + gen)
        us, scores, harmed, spent = [], [], 0, 0
        while spent + lam <= pb.adversary:  # whole CMA-ES generations within the budget of rollouts
            x = search.ask()
            idx = 10**7 + gen * 10**4 + spent + np.arange(lam)  # each rollout its own stream
            spent += lam
            m = {k: np.asarray(v)[0] for k, v in space.evaluate(params, x, idx, chunk=pb.chunk).items()}
            s = people.scores(m, pb.adversary_event, self.guarded)
            harmed += int(people.harmed(m, pb.adversary_event, self.guarded).sum())
            us.append(x)
            scores.append(s)
            search.tell(x, np.argsort(np.where(np.isnan(s), -np.inf, s), kind="stable"))
        if not us:
            return {"rollouts": 0, "harmed": 0, "kept": 0}
        u, s = np.concatenate(us), np.concatenate(scores)
        worst = np.argsort(np.where(np.isnan(s), -np.inf, s), kind="stable")[:pb.adversary_keep]
        self.hard_u = np.concatenate([self.hard_u, u[worst]])
        first = 10**6 + self.hard_keys.shape[0]
        new_keys = jax.random.key_data(jax.vmap(jax.random.key)(jax.numpy.arange(first, first + worst.size)))
        self.hard_keys = np.concatenate([self.hard_keys, np.asarray(new_keys)])
        found = {"generation": gen, "rollouts": int(s.size), "harmed": harmed, "kept": int(worst.size),
                 "scores": s[worst].tolist(), "setting": chosen}
        self.adversaries.append(found)
        return found

    def state(self) -> dict:
        """What a checkpoint keeps of the race (:func:`run`): the hard people (points and rollout
        keys), each generation's record and the adversaries'; the pool is rebuilt from them."""
        return {"hard_u": self.hard_u.tolist(), "hard_keys": self.hard_keys.tolist(),
                "generations": self.generations, "adversaries": self.adversaries, "last_rollouts": self.last_rollouts}

    def restore(self, state: dict) -> None:
        """The race of a checkpoint's :meth:`state`."""
        self.hard_u = np.asarray(state["hard_u"], np.float64).reshape((-1, self.space.dim))
        self.hard_keys = np.asarray(state["hard_keys"], self.train_keys.dtype).reshape((-1,) + self.train_keys.shape[1:])
        self.generations, self.adversaries = list(state["generations"]), list(state["adversaries"])
        self.last_rollouts, self._pool = int(state["last_rollouts"]), None

    def record(self) -> dict:
        """What best.json says of the racing: the rule, the rollouts of each generation, the
        adversaries, the hard people's points."""
        from erg_jax.batch.search import racing

        return {"rule": racing.__doc__.strip().split("\n\n")[1].replace("\n", " "),
                "rates": {"max_static_rate": self.pb.max_static_rate,
                          "max_robot_moving_rate": self.pb.max_robot_moving_rate,
                          "robot_moving": self.pb.robot_moving,
                          "max_energy_over_limit_rate": self.pb.max_energy_rate,
                          "bound": "exact one-sided 95 % (Clopper–Pearson) upper bounds over the training people x "
                                   "model error; a maximum of 0 allows no harm"},
                "training_scenarios": int(self.train.shape[0]), "race_start": self.pb.race_start,
                "rollouts": int(sum(g["rollouts"] for g in self.generations)),
                "exhaustive_rollouts": int(sum(len(g["status"]) * g["scenarios"] for g in self.generations)),
                "generations": self.generations, "adversaries": self.adversaries,
                "hard_people": self.hard_u.tolist(), "coordinates": self.space.coordinates}


def _estimate(pb, cfg, ex, chosen: dict, guarded, backend, say) -> dict:
    """The chosen setting's harm rate by importance sampling over the training people's cube
    (``[estimate]``: :mod:`erg_jax.batch.adversary.importance`; every stage one batched call)."""
    from erg_jax.batch import evaluate, knobs
    from erg_jax.batch.adversary import importance, people

    spec = pb.estimate
    space = people.space(cfg, weights=pb.train["weights"], mismatch=pb.mismatch, backend=backend)
    params = evaluate.stack_params(space.ex.params, {knobs.knob_field(n): np.asarray([v]) for n, v in chosen.items()})

    def stage(t, u, w):
        m = {k: np.asarray(v)[0] for k, v in space.evaluate(params, u, 2 * 10**7 + t * spec["n"] + np.arange(len(u)),
                                                             chunk=pb.chunk).items()}
        return people.scores(m, spec["event"], guarded), people.harmed(m, spec["event"], guarded)

    stages = importance.estimate(stage, space.dim, spec["n"], spec["stages"], spec["seed"])
    out = {**importance.summary(stages), "event": spec["event"], "rule": people.EVENTS[spec["event"]][1]}
    if out["harms"]:
        say(f"  estimate: P({spec['event']}) ≈ {out['estimate']:.4g} [{out['ci95'][0]:.4g}, {out['ci95'][1]:.4g}] "
            f"(importance sampling, {out['rollouts']} rollouts, ESS {out['ess']:.0f})")
    else:  # no estimate to state: only the conservative bound, which at a small n says little
        say(f"  estimate: P({spec['event']}): no harm in {out['rollouts']} importance-sampled rollouts (ESS "
            f"{out['ess']:.0f}); its conservative upper 95 % bound is {out['ci95'][1]:.4g}")
    return out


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


def _validate(pb, cfg, base_ex, chosen: dict, guarded) -> dict:
    """The chosen setting and the base (hand-tuned) setting on the validation motions
    (the training ones where ``validation = "train"``, said in ``validated_on``)."""
    from erg_jax import config
    from erg_jax.batch import evaluate

    ex, tracks, keys = config.sample_people(base_ex, pb.validation_people)
    draws = sections.mismatch_draws(pb.mismatch, pb.validation_people, ex.t_erg)  # one per validation motion
    base_vals = {n: knobs.knob_value(cfg, n) for n in chosen}
    params = evaluate.stack_params(ex.params, {knobs.knob_field(n): [base_vals[n], chosen[n]] for n in chosen})
    m = evaluate.evaluate(ex, params, tracks, keys, mismatch=draws, chunk=pb.chunk)
    vals = {n: np.asarray([base_vals[n], chosen[n]]) for n in chosen}
    con = pb.constraints(guarded)
    obj, excess, detail = ranking.scores(m, con, pb.objective, vals)
    per_all = ranking.per_motion(m, pb.objective, vals)
    out = {"validated_on": _validation_label(pb), "plant": ex.backend}
    if draws is not None:
        out["mismatch"] = {"stream": _mismatch_record(pb)["validation_stream"], "drawn": list(draws),
                           "scenarios": int(m["contact_count"].shape[1])}
    for i, label in enumerate(("base", "tuned")):
        n = m["contact_count"].shape[1]
        static_any = np.zeros(n, bool)
        for k in con.static:
            static_any |= m[k][i] > 0
        objective = stats.mean(per_all[i])
        out[label] = {
            "parameters": base_vals if label == "base" else chosen,
            "objective_mean": float(obj[i]),  # NaN if any motion has no value (e.g. never settled)
            "objective_ci95": objective["ci95"],
            "objective_n": objective["n"],
            "static_violation": stats.rate_of(static_any),
            "robot_moving_contact": stats.rate_of(m["contact_robot_moving"][i] > 0),
            # the same on either plant (people.EVENTS["robot_moving_first_contact"]): decided before any contact force
            "robot_moving_first_contact": stats.rate_of(m["first_contact_robot_moving"][i] > 0),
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

    from erg_jax import config, provenance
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
    say = printer(quiet)
    cfg = config.load(pb.base, list(pb.overrides))
    base_ex = config.experiment(cfg, backend)
    chosen = {n: float(result["best_on_training"][n]) for n in pb.free}
    say(f"erg-jax tune --revalidate {folder}: the base and the chosen setting on the validation motions "
        f"{_validation_label(pb)} of {pb.source}")
    validation = _validate(pb, cfg, base_ex, chosen, guarded_by(cfg.erg["dsm"]))
    stamp = {**provenance.stamp(), "problem_file": pb.source}
    result.update(validation=validation, validation_set=_validation_label(pb), mismatch=_mismatch_record(pb),
                  revalidated=stamp)
    prov = export.provenance_of(folder / "tuned.toml")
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
    if front:  # the front under the feasible points, so each feasible candidate stays visible
        ax.plot([sign * r["objective"] for r in front], [r[safety] for r in front], "r-", lw=1, zorder=2,
                label="Pareto front")
    if feas:
        ax.scatter([sign * r["objective"] for r in feas], [r[safety] for r in feas], s=14, zorder=3,
                   edgecolors=["r" if any(r is f for f in front) else "none" for r in feas], label="feasible")
    else:
        ax.set_title(f"no feasible candidate among {len(rows)}", fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mean minimum distance (m)" if safety == "min_distance_mean" else "mean smallest DSM Δ")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "pareto.png", dpi=110)
    plt.close(fig)
