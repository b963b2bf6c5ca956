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
    robot_moving = "first_contact"             # or "every_onset"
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
    generations = 8                            # per round
    max_seconds = 0                            # stop after the generation that passes it (0: no limit)
    seed = 0
    start = { "erg.kappa_s" = 200.0 }          # CMA-ES's first mean (absent: the base config's values)
    sigma0 = 0.25                              # CMA-ES's initial step, unit-cube units
    refine_steps = 0                           # Adam steps (optax) on the gradient afterwards
    refine_lr = 0.02                           # in unit-cube units
    racing = false                             # race each generation (erg_jax.batch.search.racing)
    rounds = 1                                 # racing: rounds of search → people adversary (below)
    adversary = 0                              # racing: the adversary's rollouts after each round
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

Rounds (racing, ``adversary`` > 0): sampled training people bound the average person, not the
worst one, so the people an adversary finds become training people. A round is a search of
``generations`` generations raced on the training people and the hard people found so far (every
candidate must harm none of them); then the people adversary
(:data:`erg_jax.batch.adversary.searchers.PEOPLE`, ``adversary`` rollouts over the people ×
model-error cube, for ``adversary_event``) attacks the round's best; every harmful person it found
joins the hard people of the next round, whose CMA-ES starts from the previous round's best. The rounds end
when the adversary's budget finds no harm (the round *passed*) or after ``rounds``. The chosen
setting is the last round's best: the one every hard person was raced against. What a passed
round means is written beside the rounds' table (:func:`scenario_bound`).

The tuner never hands over a setting it cannot stand behind: the chosen setting is exported
(``tuned.toml``) only where it is feasible on the validation people under the problem's
constraints (a racing problem's rates by their exact upper 95 % bounds, as in the race) and
ranks ahead of the base setting there by Deb's rules (feasible where the base is not, or both
feasible and a better objective), and where the last round's adversary found no harm against it.
Otherwise ``result["refused"]`` says why, first, and ``erg-jax tune`` exits non-zero; the
candidates, the rounds and ``best.json`` stay for inspection.

Results folder (a results store's, :class:`erg_jax.batch.results.store.ChunkedRun`): the search is
written as it goes, one chunk per generation (``chunks/``: its candidates' rows and points) and one
per round's adversary (its people, their scores and harms), under a manifest whose fingerprint
(problem text, resolved base config, versions, device kind) a ``--resume`` must match: the finished
generations are not evaluated again (CMA-ES is replayed from its seed with their stored rankings,
and each replayed generation must draw exactly its stored candidates), nor the finished
adversaries, so a resumed run writes what an uninterrupted one would have. After every round (and
every generation) ``candidates.parquet`` (every evaluated candidate) and ``rounds.json`` /
``rounds.csv`` (each round: candidates, certified, its best, the adversary's rollouts, best margin
and harmful people added, the scenario bound) are rewritten. At the end: ``pareto.csv`` /
``pareto.png`` (feasible candidates: objective against minimum distance), ``best.json`` (the
chosen setting and the base setting on the *validation* motions: rates with exact Clopper–Pearson
intervals, means with Student-t intervals, each with n; the verdict), ``tuned.toml`` (the chosen
setting, :mod:`erg_jax.deploy.export`; absent when refused). A search that ``max_seconds`` (this
call's search time) stopped with generations left writes its results as they are, and ``--resume``
searches on from the next generation.
"""

from __future__ import annotations

import json
import math
import pathlib
import time
import types

import numpy as np

from erg_jax import files
from erg_jax.batch import cmaes, cube, knobs, ranking, sections, stats
from erg_jax.batch.search import refine
from erg_jax.batch.results import store
from erg_jax.batch.search.problem import TRAIN, Problem, load, loads, raw_base
from erg_jax.batch.limits import guarded as guarded_by
from erg_jax.errors import ErgJaxError
from erg_jax.output import printer

__all__ = ["revalidate", "Problem", "load", "loads", "run", "TRAIN", "COMMAND", "scenario_bound", "BETA",
           "HARD_KEYS"]

COMMAND = "erg-jax tune"
#: the confidence of the scenario bound written beside the rounds' table: 1 − BETA
BETA = 0.05
#: the first rollout-key index of a round's adversary (round r: HARD_KEYS + r · 10^4 + i), so that a hard
#: person is raced with the key it was found with, and no training person's stream is reused
HARD_KEYS = 10**7
#: the candidate columns every row has, before the knobs and the details
_ROW = ("generation", "round", "candidate")
_RACE_DETAIL = ("scenarios_seen", "static_upper95", "robot_moving_upper95", "energy_upper95", "static_harmed",
                "robot_moving_harmed", "energy_harmed", "min_distance_mean", "min_dsm_mean")


def scenario_bound(n: int, d: int, beta: float = BETA) -> dict:
    """What n scenarios, every one of them unharmed by a setting chosen among d free knobs, say of
    a fresh scenario (the scenario approach, Campi and Garatti 2008): it is harmed with
    probability at most ε with confidence 1 − β, where ε solves Σ_{i<d} C(n, i) ε^i (1 − ε)^(n−i) = β
    (exact) and, in the closed form n ≥ (2/ε)(ln(1/β) + d), ε = (2/n)(ln(1/β) + d). Both assume a
    convex problem, which this is not, and independent scenarios, which the adversary's are not:
    read ε as the size of the claim the random scenarios alone could carry, and
    (2/ε)(ln(1/β) + d) as the scenarios a claim of ε needs."""
    from scipy import stats as sps

    n, d = int(n), int(d)
    closed = min(1.0, 2.0 / n * (math.log(1.0 / beta) + d)) if n > 0 else 1.0
    exact = float(sps.beta.ppf(1.0 - beta, d, n - d + 1)) if n > d else 1.0
    return {"n": n, "d": d, "beta": beta, "epsilon_closed_form": closed, "epsilon_exact": exact,
            "rule": "eps = (2/n)(ln(1/beta) + d) (closed form); exact: Σ_{i<d} C(n,i) eps^i (1-eps)^(n-i) = beta"}


# --------------------------------------------------------------------------- running


def run(pb: Problem, out, *, force: bool = False, resume: bool = False, quiet: bool = False, backend=None) -> dict:
    """Search (in rounds against the people adversary, where the problem has one), validate the
    chosen setting on the validation motions, and export it where it stands (the module
    docstring). ``out`` is a results store's folder: ``resume`` completes an interrupted run of
    it (its finished generations and adversaries kept), ``force`` replaces it. Returns what
    ``best.json`` holds; ``result["exported"]`` is None and ``result["refused"]`` says why where
    nothing was exported."""
    import jax

    from erg_jax import config, provenance
    from erg_jax.batch import evaluate

    out = pathlib.Path(out)
    if resume and force:
        raise ErgJaxError("tune: --resume completes an interrupted run and --force starts again: give one of them")
    folder = store.ChunkedRun(out, COMMAND, resume=resume, force=force)
    say = printer(quiet)
    cfg = config.load(pb.base, list(pb.overrides))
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
    race = _Race(pb, cfg, ex, keys, guarded, backend) if pb.racing else None
    G, P = pb.generations, pb.population
    adv_rows = race.adversary_rollouts() if race is not None and pb.adversary else 0
    per_round = G + (1 if adv_rows else 0)
    sizes = [P if j < G else adv_rows for _ in range(pb.rounds) for j in range(per_round)]
    plan = types.SimpleNamespace(chunk=pb.chunk, n_chunks=len(sizes), n_pairs=sum(sizes), n_params=P,
                                 n_scenarios=n_train, devices=jax.devices())
    dtype = str(np.dtype(ex.dtype))
    fp = store.fingerprint(pb.text, cfg, plan, ex.backend, dtype, provenance.device_info()["device_kind"], draws,
                           source="tuning problem")
    folder.start(fp, {"command": COMMAND, "problem": pb.text, "problem_file": pb.source,
                      "mismatch": _mismatch_record(pb), "backend": ex.backend, "dtype": dtype,
                      "chunks": {"per_round": per_round, "generations": G, "population": P,
                                 "adversary_rollouts": adv_rows, "rounds": pb.rounds,
                                 "rule": "chunk r·per_round + g: round r's generation g (g < generations), then its "
                                         "adversary"},
                      **provenance.stamp()},
                 len(sizes), max(sizes), sum(sizes), quiet=True, sizes=sizes, after_chunk=lambda i: _after_chunk(i))
    kept = set(folder.done)  # the chunks of an earlier call
    rows, rounds = [], []
    t_call = time.perf_counter()  # max_seconds counts this call's search: a resumed run gets it again
    columns = [*_ROW, *names, "objective", "constraint_excess", "feasible",
               *(ranking.DETAILS if race is None else _RACE_DETAIL), "rejected",
               *(() if race is None else ("race_status", "race_scenarios", "race_hard"))]

    def evaluate_population(u, gen, rnd):  # rows of a generation's candidates (also the refinement's)
        u = np.asarray(u, np.float64)
        vals = knobs.from_unit(pb.free, u)
        why = knobs.disallowed(raw, vals, str(pb.base))
        rejected = np.array([w is not None for w in why])
        status = [""] * len(why)
        if rejected.all():  # nothing to simulate
            obj, excess = np.full(len(why), np.nan), np.full(len(why), np.inf)
            detail = {k: obj for k in (ranking.DETAILS if race is None else _RACE_DETAIL)}
        else:
            # a refused candidate is simulated as the base setting (same compiled shape), then ranked infeasible
            sim = {n: np.where(rejected, base_vals[n], v) for n, v in vals.items()}
            params = evaluate.stack_params(ex.params, {knobs.knob_field(n): v for n, v in sim.items()})
            if race is not None:
                obj, excess, detail, status = race.generation(params, vals, rejected)
            else:
                m = evaluate.evaluate(ex, params, tracks, keys, mismatch=draws, chunk=pb.chunk)
                obj, excess, detail = ranking.scores(m, pb.constraints(guarded), pb.objective, vals, rejected)
        out_rows = []
        for i in range(u.shape[0]):
            row = {"generation": gen, "round": rnd, "candidate": len(rows) + i, **{n: float(vals[n][i]) for n in names},
                   "objective": float(obj[i]), "constraint_excess": float(excess[i]), "feasible": bool(excess[i] <= 0),
                   **{k: float(v[i]) for k, v in detail.items()},
                   "rejected": "" if why[i] is None else f"not allowed by the base config: {why[i]}"}
            if race is not None:
                row.update(race_status=status[i], race_scenarios=race.pool_size, race_hard=race.hard)
            out_rows.append(row)
        return out_rows

    def best_of(cands):  # the feasible candidate of smallest objective, or None
        ok = [r for r in cands if r["feasible"] and np.isfinite(r["objective"])]
        return min(ok, key=lambda r: r["objective"]) if ok else None

    def say_generation(g_rows, rnd_rows, seconds, replayed):
        feasible = sum(r["feasible"] for r in g_rows)
        refused = sum(bool(r["rejected"]) for r in g_rows)
        b = best_of(rnd_rows)
        rollouts = "" if race is None else f" ({int(np.nansum([r['scenarios_seen'] for r in g_rows]))} rollouts, " \
                                           f"{race.hard} hard people)"
        where = f"round {g_rows[0]['round'] + 1} " if pb.rounds > 1 else ""
        say(f"  {where}generation {g_rows[0]['generation'] % G + 1}: {feasible}/{len(g_rows)} "
            + ("feasible" if race is None else "certified feasible") + rollouts
            + (f" ({refused} refused by the base config)" if refused else "")
            + f"; best feasible {pb.objective} in the round: {'none' if b is None else format(b['objective'], '.4f')}"
            + (" (stored)" if replayed else f" ({seconds:.0f} s)"))

    say(f"{COMMAND} {pb.name}: {pb.method}, " + (f"up to {pb.rounds} rounds of " if pb.rounds > 1 else "")
        + f"{G} x {P} candidates x {n_train} training scenarios"
        + ("" if draws is None else f" (each with its draw of {', '.join(draws)})")
        + f"; objective mean {pb.objective}"
        + (f"; a {pb.adversary}-rollout people adversary ({pb.adversary_event}) after each round" if adv_rows else "")
        + (f"; resuming {out}/ ({len(kept)} chunk(s) kept)" if kept else ""))
    stopped, chosen_round, best, searched = None, None, None, 0
    try:
        for rnd in range(pb.rounds):
            start_row = best if rnd else {**base_vals, **(pb.start or {})}
            start = knobs.to_unit(pb.free, {n: np.asarray([start_row[n]]) for n in names})[0]
            seed = pb.seed + 1000 * rnd
            if pb.method == "sobol":
                u_all = cube.points("sobol", P * G, dim, seed)
            else:
                search = cmaes.Search(dim, np.clip(start, 0.05, 0.95), pb.sigma0, P, seed)
            rnd_rows = []
            for g in range(G):
                chunk, gen = rnd * per_round + g, rnd * G + g
                x = u_all[g * P:(g + 1) * P] if pb.method == "sobol" else search.ask()  # CMA-ES: inside the cube
                t0 = time.perf_counter()
                if chunk in folder.done:  # replayed: the same seed and rankings must draw the same candidates
                    stored = folder.done[chunk]
                    if not np.array_equal(x, stored["x"]):
                        raise ErgJaxError(f"tune --resume: {pb.method} drew other candidates for round {rnd + 1} "
                                          f"generation {g + 1} than {store.chunk_path(out, chunk)} holds "
                                          f"({cmaes.ENGINE}); start again with --force")
                    g_rows = _rows_of(stored, columns)
                else:
                    g_rows = evaluate_population(x, gen, rnd)
                    folder.keep(chunk, {"x": x, **_arrays(g_rows, columns)}, time.perf_counter() - t0)
                rows.extend(g_rows)
                rnd_rows.extend(g_rows)
                searched += 1
                say_generation(g_rows, rnd_rows, time.perf_counter() - t0, chunk in kept)
                if pb.method != "sobol":
                    search.tell(x, ranking.rank(np.array([r["objective"] for r in g_rows]),
                                                np.array([r["constraint_excess"] for r in g_rows])))
                more = g < G - 1 or rnd < pb.rounds - 1  # the limit counts the generations this call evaluated
                if more and chunk not in kept and pb.max_seconds and time.perf_counter() - t_call > pb.max_seconds:
                    stopped = (rnd, g)
                    break
            best, chosen_round = best_of(rnd_rows), rnd
            record = {"round": rnd, "generations": len({r["generation"] for r in rnd_rows}), "candidates": len(rnd_rows),
                      "feasible": sum(r["feasible"] for r in rnd_rows),
                      "training_scenarios": n_train, "hard_people": 0 if race is None else race.hard,
                      "best": None if best is None else {k: best[k] for k in columns if k not in ("rejected",)},
                      "scenario_bound": _round_bound(race, best, dim), "adversary": None, "passed": None}
            rounds.append(record)
            if stopped is not None:
                record["stopped"] = "max_seconds"
                break
            if adv_rows and best is not None:
                chunk = rnd * per_round + G
                t0 = time.perf_counter()
                setting = {n: best[n] for n in names}
                if chunk in folder.done:
                    found = race.restore_adversary(folder.done[chunk], rnd, setting)
                else:
                    found, arrays = race.adversary(setting, rnd)
                    folder.keep(chunk, arrays, time.perf_counter() - t0)
                record["adversary"] = found
                record["passed"] = found["harmed"] == 0
                say(f"  round {rnd + 1}: the adversary's {found['rollouts']} rollouts against the round's best: "
                    f"{found['harmed']} harmed ({pb.adversary_event}; best margin {found['best_margin']:.4g}), "
                    f"{found['added']} join the hard people (now {race.hard})")
            _write_progress(out, rows, rounds, pb, columns)
            if best is None:
                say(f"  round {rnd + 1}: no feasible candidate: nothing for the adversary to attack, the rounds end")
                break
            if record["passed"] in (None, True):
                break
    except KeyboardInterrupt:
        folder.interrupted("the same command with --resume", say)
        raise
    if stopped is not None:
        say(f"  search stopped after round {stopped[0] + 1} generation {stopped[1] + 1}: past max_seconds = "
            f"{pb.max_seconds:g}; --resume searches on from the next generation")

    refinement = None
    if pb.refine_steps and best is not None:
        n_gen = 1 + max(r["generation"] for r in rows)

        def refine_population(u, gen):  # refinement steps: rows after the search's, never stored as chunks
            nonlocal best
            new = evaluate_population(u, gen - pb.generations + n_gen, chosen_round)
            rows.extend(new)
            best = best_of([best, *new])
            return np.array([r["objective"] for r in new]), np.array([r["constraint_excess"] for r in new])

        refinement = refine.refine(pb, ex, tracks, keys, names, best, refine_population, say, draws)
    generations_run = len({r["generation"] for r in rows if r["round"] == chosen_round}) if rows else 0
    seconds = float(sum(folder.manifest["chunk_seconds"].values()))
    result = {"problem": pb.name, "problem_file": pb.source, "objective": pb.objective, "method": pb.method,
              "evaluated": len(rows), "feasible": sum(r["feasible"] for r in rows), "search_seconds": seconds,
              "generations": {"run": searched,
                              "planned": pb.generations * pb.rounds,
                              "stopped": "max_seconds" if stopped is not None else "completed"},
              "rounds": {"run": len(rounds), "limit": pb.rounds, "chosen_round": chosen_round,
                         "generations_in_chosen_round": generations_run,
                         "ended": _ended(rounds, pb, stopped)},
              "best_on_training": best, "refinement": refinement,
              "validation_set": _validation_label(pb), "mismatch": _mismatch_record(pb), "exported": None}
    if race is not None:
        result["racing"] = race.record(rows)
    refused = None
    if best is None:
        refused = f"no feasible candidate among {len(rows)}" + (f" in round {chosen_round + 1}" if pb.rounds > 1 else "")
    else:
        chosen = {n: best[n] for n in names}
        result["validation"] = _validate(pb, cfg, base_ex, chosen, guarded)
        if pb.estimate is not None:
            result["estimate"] = _estimate(pb, cfg, ex, chosen, guarded, backend, say)
        last = rounds[-1].get("adversary") if rounds else None
        if last is not None and last["harmed"]:
            refused = (f"the people adversary harmed the chosen setting {last['harmed']} time(s) in its last round "
                       f"({pb.adversary_event}, best margin {last['best_margin']:.4g}) and the round limit "
                       f"({pb.rounds}) was reached")
        elif not result["validation"]["verdict"]["better"]:
            refused = result["validation"]["verdict"]["why"]
    if refused is not None:
        result["refused"] = f"{COMMAND}: not exported: {refused}"
        say(f"  {result['refused']}")
    else:
        tuned = config.load(pb.base, list(pb.overrides) + knobs.knob_overrides(cfg, chosen))
        from erg_jax.deploy import export

        prov = {"tuning_problem": pb.source, "method": pb.method, "search_seed": pb.seed,
                "train": json.dumps(pb.train), "validation_set": result["validation_set"],
                "validation": json.dumps(result["validation"]), "mismatch": json.dumps(result["mismatch"]),
                **({"racing": json.dumps({k: v for k, v in result["racing"].items() if k != "generations"})}
                   if race is not None else {}),
                **({"rounds": json.dumps(_rounds_brief(rounds))} if adv_rows else {}),
                **({"estimate": json.dumps({k: v for k, v in result["estimate"].items() if k != "stages"})}
                   if "estimate" in result else {}),
                "git": json.dumps(provenance.git_commit()), "date": provenance.now_utc()}
        export.export(tuned.controller, out / "tuned.toml", prov)
        result["exported"] = "tuned.toml"
    if not result["exported"] and (out / "tuned.toml").exists():
        (out / "tuned.toml").unlink()  # a resumed run that refuses leaves no earlier call's choice behind
    _write_progress(out, rows, rounds, pb, columns)
    _pareto(out, rows, pb.objective)
    files.write_json(out / "best.json", result, default=float)
    if result["generations"]["stopped"] == "completed":
        folder.finish()  # a search a time limit stopped stays resumable
    say(f"  wrote {out}/ (candidates.parquet, rounds.json, pareto.csv/png, best.json, "
        + ("tuned.toml, " if result["exported"] else "") + "manifest.json, chunks/)")
    return result


def _after_chunk(i: int) -> None:
    """Hook called after each chunk is on disk (tests interrupt a run here)."""


def _ended(rounds: list[dict], pb: Problem, stopped) -> str:
    """Why the rounds ended, in words."""
    if stopped is not None:
        return "max_seconds"
    if not rounds:
        return "no round"
    last = rounds[-1]
    if last["best"] is None:
        return "no feasible candidate"
    if last["adversary"] is None:
        return "no adversary" if not pb.adversary else "completed"
    return "passed: the adversary found no harm" if last["passed"] else "round limit"


def _arrays(rows: list[dict], columns: list[str]) -> dict:
    """A generation's rows as chunk arrays, one per column."""
    out = {}
    for k in columns:
        v = [r[k] for r in rows]
        out[f"row.{k}"] = np.asarray(v, str) if isinstance(v[0], str) else np.asarray(v)
    return out


def _rows_of(chunk: dict, columns: list[str]) -> list[dict]:
    """The rows of a stored generation chunk, as :func:`_arrays` stored them."""
    n = chunk["x"].shape[0]
    out = []
    for i in range(n):
        row = {}
        for k in columns:
            v = chunk[f"row.{k}"][i]
            row[k] = str(v) if v.dtype.kind == "U" else bool(v) if v.dtype.kind == "b" else \
                int(v) if v.dtype.kind in "iu" else float(v)
        out.append(row)
    return out


def _round_bound(race, best: dict | None, d: int) -> dict | None:
    """The scenario bound of a round's best on the random training scenarios it saw, where it
    harmed none of them (:func:`scenario_bound`); None without a race or a best."""
    if race is None or best is None:
        return None
    n = int(best["scenarios_seen"]) - int(best["race_hard"])
    k = race.training_harms(best)
    if k:
        return {"applies": False, "why": f"the round's best harmed {k} of the {n} random training scenarios it saw",
                "n": n}
    return {"applies": True, **scenario_bound(n, d)}


def _rounds_brief(rounds: list[dict]) -> list[dict]:
    """The rounds as a tuned file's provenance keeps them."""
    return [{"round": r["round"], "hard_people": r["hard_people"],
             "best_objective": None if r["best"] is None else r["best"]["objective"],
             "adversary": None if r["adversary"] is None else
             {k: r["adversary"][k] for k in ("rollouts", "harmed", "best_margin", "added")}} for r in rounds]


ROUNDS_RULE = (
    "A round is a search of [search] generations raced on the training people and the hard people found so far "
    "(a candidate that harms a hard person is out); then the people adversary attacks the round's best with "
    "[search] adversary rollouts, and every harmful person it found joins the hard people of the next round, "
    "which starts its CMA-ES from the previous round's best. The rounds end when the adversary finds no harm, or at "
    "[search] rounds; the chosen setting is the last round's best.")
ROUNDS_MEANING = (
    "A round passed where the people adversary's budget found no harm against its best. That is a search's "
    "silence, not a rate: how much it means is what the adversary is measured to find against settings known to "
    "harm (docs/evidence.md). The random training scenarios say more where the round's best harmed none of "
    "them: by the scenario approach (Campi and Garatti 2008) a setting of d free knobs chosen to harm none of n "
    "independent scenarios harms a fresh one with probability at most eps = (2/n)(ln(1/beta) + d) with "
    "confidence 1 - beta (exact: the beta-quantile of Beta(d, n - d + 1)), i.e. a claim of eps needs "
    "n >= (2/eps)(ln(1/beta) + d) scenarios; it assumes a convex problem, which this is not, so read it as the "
    "claim the training set could carry, not as a guarantee. The rate itself is measured on fresh people.")


def _write_progress(out: pathlib.Path, rows: list[dict], rounds: list[dict], pb: Problem, columns) -> None:
    """candidates.parquet and the rounds' table (rounds.json, rounds.csv), as far as the run got."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if rows:
        table = {k: [r[k] for r in rows] for k in rows[0]}
        files.write_with(out / "candidates.parquet", lambda fh: pq.write_table(pa.table(table), fh))
    files.write_json(out / "rounds.json", {"rule": ROUNDS_RULE,
                                           "meaning": ROUNDS_MEANING, "adversary_event": pb.adversary_event,
                                           "rounds": rounds}, default=float)
    head = ["round", "candidates", "feasible", "hard_people", "best_objective", "adversary_rollouts",
            "adversary_harmed", "adversary_best_margin", "adversary_first_harm_after", "added", "passed",
            "random_scenarios_clean", "epsilon_closed_form", "epsilon_exact"]
    lines = [",".join(head)]
    for r in rounds:
        a, b, s = r["adversary"] or {}, r["best"] or {}, r["scenario_bound"] or {}
        vals = [r["round"], r["candidates"], r["feasible"], r["hard_people"], b.get("objective", ""),
                a.get("rollouts", ""), a.get("harmed", ""), a.get("best_margin", ""), a.get("first_harm_after", ""),
                a.get("added", ""), "" if r["passed"] is None else r["passed"], s.get("n", "") if s.get("applies") else "",
                s.get("epsilon_closed_form", ""), s.get("epsilon_exact", "")]
        lines.append(",".join("" if v is None else str(v) for v in vals))
    files.write_text(out / "rounds.csv", "\n".join(lines) + "\n")


class _Race:
    """A racing tuner's state: the training people as cube points (:mod:`erg_jax.batch.adversary.people`),
    the hard people the adversary added (points and rollout keys), and each generation's race
    (:mod:`erg_jax.batch.search.racing`)."""

    def __init__(self, pb, cfg, ex, keys, guarded, backend):
        import jax

        from erg_jax.batch.adversary import people, searchers

        self.pb, self.ex, self.guarded = pb, ex, guarded
        self.space = people.space(cfg, weights=pb.train["weights"], mismatch=pb.mismatch, backend=backend)
        self.train = self.space.points(pb.train["count"], pb.train["seed"])
        self.train_keys = np.asarray(jax.random.key_data(keys))  # the training people's own rollout keys
        self.hard_u = np.zeros((0, self.space.dim))
        self.hard_keys = np.zeros((0,) + self.train_keys.shape[1:], self.train_keys.dtype)
        self.rates = pb.rates(guarded)
        self.adversary_spec = searchers.PEOPLE
        self._pool = None

    @property
    def hard(self) -> int:
        return int(self.hard_u.shape[0])

    @property
    def pool_size(self) -> int:
        return self.hard + int(self.train.shape[0])

    def adversary_rollouts(self) -> int:
        """The rollouts of each round's adversary: whole generations within ``[search] adversary``."""
        lam = min(self.adversary_spec.lam(self.space.dim), self.pb.adversary)
        return lam * (self.pb.adversary // lam)

    def generation(self, params, vals, rejected):
        """(objective, excess, detail, status) of a generation, raced: Deb's ranking of them is the
        race's outcome (certified feasible first by the objective, then the uncertified finishers,
        then those put out as worse, then the infeasible; later out before earlier)."""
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
        n = len(rejected)
        obj = np.full(n, np.nan)
        excess = np.full(n, np.inf)
        detail = {k: np.full(n, np.nan) for k in _RACE_DETAIL}
        status = [""] * n
        for j, i in enumerate(allowed):
            st, b = r.status[j], r.bounds[j]
            status[i] = st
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
            for k in racing.RATES:  # on the random training scenarios it saw (the hard ones: bounds["hard"])
                detail[f"{k}_harmed"][i] = b[k]["count"] if b else np.nan
        return obj, excess, detail, status

    def training_harms(self, row: dict) -> int:
        """The constrained harms a candidate row had on the random training scenarios it saw."""
        from erg_jax.batch.search import racing

        maxima = self.rates.maxima()
        return int(sum(row[f"{k}_harmed"] for k in racing.RATES if maxima[k] < 1.0))

    def adversary(self, chosen: dict, rnd: int) -> tuple[dict, dict]:
        """The people adversary (:data:`erg_jax.batch.adversary.searchers.PEOPLE`) against the
        setting ``chosen`` (knob → value): its rollouts (whole generations within ``[search]
        adversary``) over the people × model-error cube for ``adversary_event``; every harmful
        person (at most ``adversary_keep``, lowest scores first, where that is > 0) joins the hard
        people with the rollout key it was found with. Returns its record and its chunk arrays."""
        from erg_jax.batch import evaluate, knobs
        from erg_jax.batch.adversary import people, searchers

        pb, space = self.pb, self.space
        params = evaluate.stack_params(self.ex.params, {knobs.knob_field(n): np.asarray([v]) for n, v in chosen.items()})
        first = HARD_KEYS + rnd * 10**4

        def evaluate_at(u, i):
            m = {k: np.asarray(v)[0] for k, v in space.evaluate(params, u, first + i, chunk=pb.chunk).items()}
            return people.scores(m, pb.adversary_event, self.guarded), people.harmed(m, pb.adversary_event, self.guarded)

        found = searchers.hunt(evaluate_at, space.dim, pb.adversary, self.adversary_spec, pb.seed * 1000 + rnd)
        arrays = {"u": found["u"], "score": found["score"], "harm": found["harm"],
                  "key_index": first + found["index"], "search_generation": found["generation"],
                  **{f"setting.{n}": np.full(found["u"].shape[0], v) for n, v in chosen.items()}}
        return self.restore_adversary(arrays, rnd, chosen), arrays

    def restore_adversary(self, arrays: dict, rnd: int, chosen: dict) -> dict:
        """Add a round's adversary (its chunk ``arrays``) to the hard people; its record."""
        import jax

        for n, v in chosen.items():  # the stored adversary attacked the round's best
            if not np.allclose(arrays[f"setting.{n}"], v, rtol=0, atol=0):
                raise ErgJaxError(f"tune --resume: round {rnd + 1}'s stored adversary attacked {n} = "
                                  f"{float(arrays[f'setting.{n}'][0])!r}, the round's best has {v!r}; start again "
                                  "with --force")
        score, harm = np.asarray(arrays["score"], np.float64), np.asarray(arrays["harm"], bool)
        order = np.argsort(np.where(np.isnan(score), -np.inf, score), kind="stable")
        joins = order[harm[order]]
        if self.pb.adversary_keep:
            joins = joins[:self.pb.adversary_keep]
        self.hard_u = np.concatenate([self.hard_u, np.asarray(arrays["u"], np.float64)[joins]])
        idx = np.asarray(arrays["key_index"], np.int64)[joins]
        new_keys = np.asarray(jax.random.key_data(jax.vmap(jax.random.key)(jax.numpy.asarray(idx))))
        self.hard_keys = np.concatenate([self.hard_keys, new_keys.astype(self.hard_keys.dtype)])
        hits = np.flatnonzero(harm)
        worst = int(np.argmin(np.where(np.isnan(score), -np.inf, score))) if score.size else None
        return {"round": rnd, "setting": chosen, "rollouts": int(score.size), "harmed": int(harm.sum()),
                "best_margin": float(score[worst]) if worst is not None else None,
                "first_harm_after": int(hits[0]) + 1 if hits.size else None, "added": int(joins.size),
                "event": self.pb.adversary_event, "search": self.adversary_spec.record(self.space.dim),
                "added_points": np.asarray(arrays["u"], np.float64)[joins].tolist(),
                "added_scores": score[joins].tolist()}

    def record(self, rows: list[dict]) -> dict:
        """What best.json says of the racing: the rule, the rollouts of each generation (from the
        candidates' rows), the hard people's points."""
        from erg_jax.batch.search import racing

        gens = {}
        for r in rows:
            if r["race_status"]:
                g = gens.setdefault(r["generation"], {"round": r["round"], "rollouts": 0,
                                                      "scenarios": r["race_scenarios"], "hard": r["race_hard"],
                                                      "status": {}})
                g["rollouts"] += int(r["scenarios_seen"])
                g["status"][str(r["candidate"])] = r["race_status"]
        gens = [gens[k] for k in sorted(gens)]
        return {"rule": racing.__doc__.strip().split("\n\n")[1].replace("\n", " "),
                "rates": {"max_static_rate": self.pb.max_static_rate,
                          "max_robot_moving_rate": self.pb.max_robot_moving_rate,
                          "robot_moving": self.pb.robot_moving,
                          "max_energy_over_limit_rate": self.pb.max_energy_rate,
                          "bound": "exact one-sided 95 % (Clopper–Pearson) upper bounds over the training people x "
                                   "model error; a maximum of 0 allows no harm, a maximum of 1 leaves a harm free"},
                "training_scenarios": int(self.train.shape[0]), "race_start": self.pb.race_start,
                "rollouts": int(sum(g["rollouts"] for g in gens)),
                "exhaustive_rollouts": int(sum(len(g["status"]) * g["scenarios"] for g in gens)),
                "generations": gens, "hard_people": self.hard_u.tolist(), "coordinates": self.space.coordinates}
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
    feasible, failed = _feasible(pb, m, excess, detail, guarded)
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
            "feasible": bool(feasible[i]),
            **({"infeasible_by": failed[i]} if failed[i] else {}),
        }
    b, t = out["base"]["objective_mean"], out["tuned"]["objective_mean"]
    ok = np.isfinite(b) and np.isfinite(t) and b != 0 and not pb.maximize  # a knob's own value is no improvement
    out["improvement"] = float((b - t) / abs(b)) if ok else None
    out["feasible_rule"] = (_RACED_RULE if pb.racing else "no static violation of the constrained limits on any "
                            "scenario, no non-finite rollout, each constrained rate at most its maximum (the search's "
                            "own rule, ranking.excess)")
    out["verdict"] = _verdict(pb, out)
    return out


_RACED_RULE = ("each constrained rate's exact one-sided upper 95 % bound (Clopper–Pearson) within its maximum, a "
               "maximum of 0 allowing no harm and of 1 leaving the harm free (the race's own rule, "
               "erg_jax.batch.search.racing)")


def _feasible(pb, m: dict, excess: np.ndarray, detail: dict, guarded) -> tuple[np.ndarray, list[str]]:
    """(P,) whether each parameter set of validation metrics ``m`` keeps the problem's constraints,
    and what it failed (words; "" where none): a racing problem's rates by their exact upper 95 %
    bounds, as in the race; a plain problem's by the search's excess (``excess``, ``detail``:
    :func:`erg_jax.batch.ranking.scores`)."""
    from erg_jax.batch.search import racing

    n_sets = m["contact_count"].shape[0]
    if not pb.racing:
        why = []
        for i in range(n_sets):
            bad = [f"{int(detail['static_violations'][i])} static violation(s)"] if detail["static_violations"][i] else []
            bad += [f"{int(np.sum(m['nonfinite'][i]))} non-finite rollout(s)"] if np.any(m["nonfinite"][i]) else []
            for k, cap in (("robot_moving_rate", pb.max_robot_moving_rate), ("energy_over_limit_rate", pb.max_energy_rate)):
                if detail[k][i] > cap:
                    bad.append(f"{k} {detail[k][i]:.4g} > max {cap:g}")
            why.append("; ".join(bad))
        return excess <= 0, why
    harms = racing.rates_of(m, pb.rates(guarded))
    maxima = pb.rates(guarded).maxima()
    ok, why = np.ones(n_sets, bool), [""] * n_sets
    for i in range(n_sets):
        bad = []
        for k in racing.RATES:
            c, n = int(harms[k][i].sum()), int(harms[k].shape[1])
            upper = stats.one_sided(c, n)[1]
            if (maxima[k] == 0.0 and c) or (0.0 < maxima[k] < 1.0 and upper > maxima[k]):
                bad.append(f"{k} {c}/{n} (upper 95 % {upper:.4g} > max {maxima[k]:g})")
        ok[i], why[i] = not bad, "; ".join(bad)
    return ok, why


def _verdict(pb, val: dict) -> dict:
    """Whether the chosen setting ranks ahead of the base on the validation motions by Deb's rules
    (feasible where the base is not, or both feasible and a smaller objective), and why not."""
    b, t = val["base"], val["tuned"]
    where = "training motions (validation = 'train')" if pb.validation == TRAIN else "validation motions"
    sign = -1.0 if pb.maximize else 1.0
    what = f"{pb.maximize} (maximised)" if pb.maximize else f"mean {pb.objective}"
    tv, bv = sign * t["objective_mean"], sign * b["objective_mean"]
    if not t["feasible"]:
        return {"better": False, "why": f"the chosen setting fails the constraints on the {where}: "
                                        f"{t.get('infeasible_by', 'infeasible')}"}
    if not np.isfinite(t["objective_mean"]):
        return {"better": False, "why": f"the chosen setting's {what} has no value on some of the {where}"}
    if b["feasible"] and np.isfinite(b["objective_mean"]) and not t["objective_mean"] < b["objective_mean"]:
        return {"better": False, "why": f"the chosen setting is not better than the base setting on the {where}: "
                                        f"{what} {tv:.4g} against the base's {bv:.4g}, both within the constraints"}
    why = ("the base setting fails the constraints there" if not b["feasible"] else
           f"{what} {tv:.4g} against the base's {bv:.4g}, both within the constraints")
    return {"better": True, "why": f"the chosen setting ranks ahead of the base setting on the {where}: {why}"}


def revalidate(folder, pb: Problem | None = None, *, quiet: bool = False, backend=None) -> dict:
    """Measure a tuning result's chosen setting and the base setting on validation motions
    again, with this version of erg_jax (after a change of the metrics or the statistics),
    without repeating the search. The chosen setting is ``folder``'s (``best.json``); the
    problem (base config, validation motions, constraints, objective) is ``pb``, by
    default the one in the folder's manifest with paths relative to its recorded problem
    file. ``pb`` must free the same knobs. Rewrites ``best.json``'s ``validation`` (with
    ``revalidated``: date, versions, commit, problem file) and the validation in
    ``tuned.toml``'s provenance; where the chosen setting no longer ranks ahead of the base
    setting (its verdict), ``tuned.toml`` is removed and ``result["refused"]`` says why."""

    from erg_jax import config, provenance
    from erg_jax.deploy import export

    folder = pathlib.Path(folder)
    man = store.manifest(folder, COMMAND)
    best_path = folder / "best.json"
    if not best_path.is_file() or not (folder / "tuned.toml").is_file():
        raise ErgJaxError(f"{folder}: no best.json and tuned.toml: a tuning run that exported no setting has "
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
    if not validation["verdict"]["better"]:
        result.update(refused=f"{COMMAND} --revalidate: tuned.toml removed: {validation['verdict']['why']}",
                      exported=None)
        say(f"  {result['refused']}")
        (folder / "tuned.toml").unlink()
        files.write_json(best_path, result, default=float)
        return result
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
