"""The falsifier: a search of static worlds for a violation of the limits a config's DSM guards.

    erg-jax falsify CONFIG [--set key=value ...] [--n N] [--method random|cmaes] [--seed S]
                    [--ranges FILE] [--chunk C] [--out DIR] [--resume] [--force]

A world is a start at rest, joint reference steps and static obstacles, drawn in the
ranges of :data:`erg_jax.batch.adversary.worlds.RANGES` (a TOML file of the same keys, ``--ranges``,
narrows them) and judged as every rollout here is: by the plant at 1 kHz, with the
true robot's capsules (``plant.robot.link_radii``). The config's own references
and static obstacles are cleared (:data:`CLEARED`, applied before the user's
``--set``) and replaced by the drawn ones, its q0 by the drawn start; everything
else (controller, plant, duration, dtype) is the config's. A world *violates* when any
limit the config's DSM guards (:func:`erg_jax.batch.limits.guarded`) is exceeded,
or its rollout goes non-finite.

The worlds' unit-cube layout, their ranges and their admissible starts: :mod:`erg_jax.batch.adversary.worlds`.

Methods, each with the same budget of N rollouts:

- ``random``: world i is drawn from (seed, i) alone (numpy's PCG64 seeded with
  ``[seed, i]``), so it does not depend on N or on the chunking.
- ``cmaes``: CMA-ES (:class:`erg_jax.batch.cmaes.Search`: the ``cmaes`` library, every
  candidate inside the cube) minimising the guarded plant margin (the smallest scaled
  margin of the guarded classes, ``guarded_margin``; a non-finite rollout ranks as the most
  violating), from the cube's centre with σ = 0.3 and Hansen's population 4 + ⌊3 ln d⌋; each
  population is one :func:`erg_jax.batch.evaluate.evaluate` call. The last generation is
  evaluated whole (one compiled shape) and only its first rollouts up to N are kept.

The results folder is a sweep's (:mod:`erg_jax.batch.results.store`): ``manifest.json``
(command ``erg-jax falsify``, config, overrides, ranges, method, seed, layout,
versions, device, plan, timings, fingerprint), ``chunks/`` (one per chunk of worlds,
one per generation for cmaes; ``--resume`` keeps them under
:func:`erg_jax.batch.results.store.check_resume`), ``metrics.parquet`` (one row per world: every
metric, ``guarded_margin``, ``violation``, the world's parameters as ``world.*``
columns), ``summary.json`` (``falsify``: the violation rate with its exact
Clopper–Pearson interval, per-class counts, the worst margin and its world, the
rollouts until the first violation; and the sweep summary of the one parameter set),
the plots of :func:`erg_jax.batch.results.report.plots` and ``falsify.png``. ``erg-jax report``,
``replay`` and ``viz`` read it as a sweep's.

The plant: both backends. Static obstacles are not part of either plant's physics
(the MJX model holds only people as contact geoms, :func:`erg_jax.law.robot.load_mjmodel`):
on both they are judged geometrically, so per-scenario worlds are arguments to one
compiled function either way. The JAX plant is the practical one on a CPU.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time

import numpy as np

from erg_jax import files
from erg_jax.batch import cmaes, cube, limits, stats
from erg_jax.batch.results import report, store
from erg_jax.batch.adversary import searchers, worlds
from erg_jax.batch.adversary.searchers import NONFINITE_RANK, SIGMA0
from erg_jax.errors import ErgJaxError, InputError
from erg_jax.output import printer, results_folder
from erg_jax.sim.rollout import VIOLATIONS

__all__ = ["METHODS", "CLEARED", "ROBOTS", "DEFAULT_N", "run", "summary_lines", "nominal_overrides", "default_out",
           "evaluate_worlds", "search", "run_people", "SIGMA0", "NONFINITE_RANK", "PEOPLE_METHODS"]

METHODS = ("random", "cmaes")
#: what ``--people`` may search with (:mod:`erg_jax.batch.adversary.searchers`)
PEOPLE_METHODS = searchers.METHODS
#: Overrides applied before the user's: the drawn worlds replace these.
CLEARED = ("scenario.references=[]", "scenario.walls=[]", "scenario.spheres=[]", "scenario.capsules=[]")
DEFAULT_N = 256
#: rollouts per chunk on a CPU unless --chunk (elsewhere: as many as fit). Measured on this project's 2-core CPU,
#: exp3's 6.5 s worlds: 0.39 s per rollout in chunks of 8, 0.35 at 16, 0.36 at 32, 0.57 at 64
DEFAULT_CPU_CHUNK = 16


# --------------------------------------------------------------------------- running

def _check_inputs(n, method, seed, chunk, population, methods=METHODS) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError("--n", n, "must be a positive number of rollouts")
    if method not in methods:
        raise InputError("--method", method, f"must be one of {list(methods)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError("--seed", seed, "must be an integer >= 0")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise InputError("--chunk", chunk, "must be a positive number of rollouts")
    if population is not None and (isinstance(population, bool) or not isinstance(population, int) or population < 4):
        raise InputError("population", population, "must be an integer >= 4 (CMA-ES: the cmaes library's weights need at least 4)")


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, np.float64)).tobytes())
    return h.hexdigest()[:16]


def evaluate_worlds(ex, gen, u, idx, chunk, guarded_idx, mismatch: dict | None = None):
    """Metrics (rows, ...) of the static worlds of the unit points ``u`` (rows, d) (``gen``:
    :func:`erg_jax.batch.adversary.worlds.generator`) with global indices ``idx`` (their keys), and
    their chunk arrays (world columns, u, guarded margin, violation); one batched
    :func:`erg_jax.batch.evaluate.evaluate` call. ``mismatch``: a checked ``[mismatch]`` spec,
    world i with the spec's draw i (:func:`erg_jax.sim.mismatch.unit_at`, stream 0), or None."""
    import jax
    import jax.numpy as jnp

    from erg_jax.batch import evaluate
    from erg_jax.sim import mismatch as mismatch_lib

    w = gen(jnp.asarray(u))
    bad = np.flatnonzero(~np.asarray(w["admissible"]))
    if bad.size:  # by construction this cannot happen: a bug, never a finding
        i = int(idx[bad[0]])
        raise ErgJaxError(f"world {i}: the generator made a start that is not admissible (start margins "
                          f"{np.asarray(w['start_margins'][bad[0]]).round(4).tolist()}); refused before evaluation")
    worlds = {k: w[k] for k in ("q0", "ref_q", "ref_start", "obstacles")}
    params = jax.tree.map(lambda x: x[None], ex.params)
    keys = jax.vmap(jax.random.key)(jnp.asarray(np.asarray(idx)))
    values = None
    if mismatch is not None:
        values = mismatch_lib.from_unit(mismatch, mismatch_lib.unit_at(mismatch, idx, 0), ex.t_erg)
    m = evaluate.evaluate(ex, params, keys=keys, worlds=worlds, mismatch=values, chunk=chunk)
    m = {k: np.asarray(v)[0] for k, v in m.items()}
    g = np.min(m["plant_margins"][:, guarded_idx], axis=1)
    viol = np.asarray(m["nonfinite"], bool).copy()
    for k in guarded_idx:
        viol |= np.asarray(m[VIOLATIONS[k]]) > 0
    extra = {"u": np.asarray(u, np.float64), "guarded_margin": g, "violation": viol,
             **{k: np.asarray(v) for k, v in w["columns"].items()}, **unit_columns(u)}
    if values:
        extra.update({k: np.asarray(v) for k, v in mismatch_lib.columns(values).items()})
    return m, extra


def unit_columns(u) -> dict[str, np.ndarray]:
    """The worlds' unit-cube points as ``u.00`` … columns of metrics.parquet: a CMA-ES world is
    its point (the searched one, no stream), so a folder kept without its chunks replays from
    these (:func:`erg_jax.batch.replay.replay`)."""
    u = np.asarray(u, np.float64)
    return {f"u.{j:02d}": u[:, j] for j in range(u.shape[1])}


def default_out(cfg, method: str, seed: int, n: int, robot: str = "nominal") -> pathlib.Path:
    tail = "" if robot == "nominal" else f"-{robot}-robot"
    return results_folder("falsify", f"{cfg.name}-{method}-seed{seed}-n{n}{tail}")


def nominal_overrides(cfg) -> list[str]:
    """``--set`` overrides that make the plant the robot the controller models: ``[plant.robot]``
    = ``[robot]`` with ``link_radii`` = ``erg.link_radii``, no control latency, no ERG delay. A guarantee is a
    statement about the controller's own model; judged on another robot, a violation could be
    the model error's, not the guarantee's (``robot = "true"`` measures that)."""
    vals = {**cfg.robot, "link_radii": list(cfg.erg["link_radii"])}
    return [f"plant.robot.{k}={json.dumps(v)}" for k, v in vals.items()] + ["plant.latency=0", "plant.erg_delay=0"]


ROBOTS = ("nominal", "true")


def run(config_path, overrides=(), *, n: int = DEFAULT_N, method: str = "random", seed: int = 0, ranges=None,
        chunk: int | None = None, out=None, resume: bool = False, force: bool = False, quiet: bool = False,
        population: int | None = None, backend: str | None = None, robot: str = "nominal",
        mismatch: str | dict | None = None, mismatch_seed: int = 0) -> dict:
    """Falsify the config ``config_path`` (with ``overrides``, as --set) on N static worlds
    into the results folder ``out`` (default results/falsify/<name>-<method>-seed<S>-n<N>);
    see the module docstring. ``ranges``: a ranges TOML file or None (the defaults);
    ``population``: CMA-ES population (default Hansen's); ``robot``: "nominal" (default:
    the plant is the controller's model, :func:`nominal_overrides`, appended after
    ``overrides``) or "true" (the config's ``[plant.robot]``: the physical capsules,
    friction, latency); ``mismatch`` (with robot "true" only): "realistic" gives world i the
    realistic preset's model-error draw i from ``mismatch_seed`` (payload, friction, damping,
    armature, sensing and control delays: :data:`erg_jax.sim.mismatch.REALISTIC`), drawn, not
    searched, also by CMA-ES; None or "none": none. Returns the summary's ``falsify`` part with
    ``out``."""
    import jax

    from erg_jax import config, provenance
    from erg_jax.batch import evaluate

    _check_inputs(n, method, seed, chunk, population)
    if robot not in ROBOTS:
        raise ErgJaxError(f"robot = {robot!r}: must be one of {list(ROBOTS)}")
    from erg_jax.batch.adversary import people as people_lib
    from erg_jax.fields import Checker
    from erg_jax.sim import mismatch as mismatch_lib

    spec = people_lib.mismatch_spec(mismatch, mismatch_seed)
    if spec is not None and robot == "nominal":
        raise InputError("--mismatch", mismatch if isinstance(mismatch, str) else "a spec",
                         "needs --robot true: the nominal robot is the controller's own model, without model error")
    overrides = list(overrides)
    cfg = config.load(config_path, list(CLEARED) + overrides)
    if robot == "nominal":
        overrides = overrides + nominal_overrides(cfg)
        cfg = config.load(config_path, list(CLEARED) + overrides)
    if spec is not None:
        mismatch_lib.check_config(spec, cfg, Checker(cfg.source))
    rng, ranges_text = worlds.load_ranges(ranges)
    layout = worlds.check_config(cfg, rng, str(ranges) if ranges else None)
    out = default_out(cfg, method, seed, n, robot) if out is None else pathlib.Path(out)
    folder = store.ChunkedRun(out, store.FALSIFY, resume=resume, force=force)
    guarded = limits.guarded(cfg.erg["dsm"])
    guarded_idx = [VIOLATIONS.index(k) for k in guarded]
    ex = config.experiment(cfg, backend)
    worlds.check_home(ex, rng)
    d = layout.dim
    lam = population or cmaes.default_population(d)
    gen = worlds.generator(ex, rng, layout)
    t_start = time.perf_counter()

    # the plan: rows per stored chunk (a chunk of worlds; for cmaes one generation), sized by the worlds' shapes
    shapes = jax.eval_shape(gen, jax.ShapeDtypeStruct((1, d), np.float64))
    probe_worlds = {k: jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes[k])
                    for k in ("q0", "ref_q", "ref_start", "obstacles")}
    if method == "random":
        default = min(DEFAULT_CPU_CHUNK, n) if jax.default_backend() == "cpu" else n
        pl = evaluate.plan(ex, 1, n, chunk=chunk or default, worlds=probe_worlds)
        rows, inner = pl.chunk, pl.chunk
        n_chunks = -(-n // rows)
        first = cube.streams(seed, range(min(rows, n)), d)
        draws = _digest(cube.streams(seed, range(n), d), np.asarray(gen(first)["q0"]))
    else:
        pl = evaluate.plan(ex, 1, lam, chunk=chunk or lam, worlds=probe_worlds)
        rows, inner = lam, pl.chunk
        n_chunks = -(-n // lam)
        x0 = cmaes.Search(d, np.full(d, 0.5), SIGMA0, lam, seed).ask()
        draws = _digest(x0, np.asarray(gen(x0)["q0"]))
    store_plan = evaluate.Plan(1, n, rows, n_chunks, pl.devices, pl.bytes_per_rollout, pl.budget)
    dtype = str(np.dtype(ex.dtype))
    device = provenance.device_info()
    run_spec = {"method": method, "seed": seed, "n": n, "robot": robot, **({"mismatch": spec} if spec else {}),
                "ranges": rng, "layout": dataclasses.asdict(layout),
            "population": lam if method == "cmaes" else None, "sigma0": SIGMA0 if method == "cmaes" else None,
            "generator": worlds.GENERATOR, **({"search": cmaes.ENGINE} if method == "cmaes" else {})}
    fp = store.fingerprint(files.jsonable(run_spec), cfg, store_plan, ex.backend, dtype,
                           device["device_kind"], source="falsify spec", extra={"world draws": draws})
    folder.start(fp, {
        "command": store.FALSIFY,
        "config": cfg.source,
        "overrides": overrides,
        "cleared": list(CLEARED),
        "resolved_base": cfg.as_dict(),
        "method": method,
        "seed": seed,
        "n": n,
        "robot": robot,
        "mismatch": spec,
        "ranges": rng,
        "ranges_file": None if ranges is None else str(ranges),
        "ranges_text": ranges_text,
        "layout": {**dataclasses.asdict(layout), "dimension": d, "coordinates": layout.coordinates},
        "search": {"population": lam, "generations": n_chunks, "sigma0": SIGMA0, "mean0": 0.5, "engine": cmaes.ENGINE,
                   "last_generation_kept": n - (n_chunks - 1) * lam} if method == "cmaes" else None,
        "guarded": guarded,
        "generator": worlds.GENERATOR,
        "parameters": {},
        "human": None,
        "backend": ex.backend,
        "dtype": dtype,
        "plan": {**store_plan.record(), "pairs": n, "parameter_sets": 1, "scenarios": n, "chunk": rows,
                 "chunks": n_chunks, "evaluate_chunk": inner, "devices": [str(x) for x in pl.devices],
                 "measured_bytes_per_pair": pl.measured_bytes_per_pair, "chunk_rule": pl.rule},
        **provenance.stamp(),
    }, n_chunks, rows, n, quiet=quiet, after_chunk=lambda i: _after_chunk(i))
    say = printer(quiet)
    say(f"erg-jax falsify {cfg.name}: {method}, {n} static worlds ({layout.references} reference step(s), "
        f"{layout.walls} wall(s), {layout.spheres} sphere(s), {layout.capsules} capsule(s); d = {d}) of "
        f"{cfg.scenario['duration']:g} s, {n_chunks} chunk(s) of {rows} ({ex.backend} plant); guarded: "
        f"{', '.join(k.removeprefix('violation_') for k in guarded)}; {len(folder.done)} chunk(s) already done")

    def evaluate_at(u, idx):
        return evaluate_worlds(ex, gen, u, idx, inner, guarded_idx, spec)

    search(folder, method, n, rows, lam, d, seed, evaluate_at, "guarded_margin", say)
    result = _write_results(out, folder.manifest, folder.merged(), guarded)
    folder.manifest["timings"] = {"this_call_s": time.perf_counter() - t_start,
                                  "chunks_s": float(sum(folder.manifest["chunk_seconds"].values())),
                                  "note": "chunk seconds include each chunk's compilation on first use"}
    folder.finish()
    say(f"  wrote {out}/ (manifest.json, metrics.parquet, summary.json, plots)")
    return {**result, "out": str(out)}


def run_people(config_path, overrides=(), *, n: int = DEFAULT_N, method: str = "random", seed: int = 0,
               event: str = "robot_moving_first_contact", mismatch: str | dict | None = "realistic",
               mismatch_seed: int = 0, weights=None, chunk: int | None = None, out=None, resume: bool = False,
               force: bool = False, quiet: bool = False, population: int | None = None, backend: str | None = None,
               sigma0: float | None = None, restarts: int | None = None, rho: float = 0.1) -> dict:
    """Search the people and the model error (:mod:`erg_jax.batch.adversary.people`'s cube) for ``event``
    on the config ``config_path`` as it is (its references, static obstacles and controller;
    ``overrides`` as --set; its scripted ``[human]`` replaced by the searched person), judged on
    its true robot (``[plant.robot]``) with the model error drawn from ``mismatch``
    ("realistic": the REALISTIC preset, its fixed fields included, draws seeded by
    ``mismatch_seed``; "none"; or a spec). ``random`` draws point i from (seed, i); ``cmaes``
    (``sigma0``, ``restarts``: by default the tuner's people adversary's,
    :data:`erg_jax.batch.adversary.searchers.PEOPLE`) and ``ce`` (``rho``) minimise the event's harm
    score (:mod:`erg_jax.batch.adversary.searchers`, ``population`` a generation); each with N rollouts.
    The default event is the first contact's (docs/evidence.md: the count of the safety case).
    The folder is a falsifier's (one parameter set, the config's own), so report, replay and viz
    read it. Returns the summary's ``falsify`` part with ``out``."""
    import jax

    from erg_jax import config
    from erg_jax.batch import evaluate
    from erg_jax.batch.adversary import people

    _check_inputs(n, method, seed, chunk, population, PEOPLE_METHODS)
    sigma0 = searchers.PEOPLE.sigma0 if sigma0 is None else sigma0
    restarts = searchers.PEOPLE.restarts if restarts is None else restarts
    adversary = None if method == "random" else searchers.Adversary(method, population, sigma0, restarts, rho)
    if event not in people.EVENTS:
        raise InputError("--event", event, f"must be one of {list(people.EVENTS)}")
    overrides = list(overrides)
    cfg = config.load(config_path, overrides)
    guarded = limits.guarded(cfg.erg["dsm"])
    space = people.space(cfg, weights=weights, mismatch=mismatch, mismatch_seed=mismatch_seed, backend=backend)
    out = (results_folder("falsify", f"{cfg.name}-people-{event}-{method}-seed{seed}-n{n}") if out is None
           else pathlib.Path(out))
    folder = store.ChunkedRun(out, store.FALSIFY, resume=resume, force=force)
    ex, d = space.ex, space.dim
    lam = adversary.lam(d) if adversary is not None else population or cmaes.default_population(d)
    t_start = time.perf_counter()
    params = jax.tree.map(lambda x: x[None], ex.params)
    rows = lam if adversary is not None else min(DEFAULT_CPU_CHUNK, n) if jax.default_backend() == "cpu" else n
    rows = chunk if (chunk and method == "random") else rows
    n_chunks = -(-n // rows)
    probe = space.tracks(np.full((1, d), 0.5))
    pl = evaluate.plan(ex, 1, rows, jax.tree.map(lambda x: np.repeat(np.asarray(x), rows, axis=0), probe),
                       chunk=chunk or rows)
    inner = pl.chunk
    first = cube.streams(seed, range(min(rows, n)), d) if adversary is None else \
        adversary.search(d, n_chunks, seed).ask()
    draws = _digest(first, np.asarray(jax.tree.leaves(space.tracks(first[:1]))[0]))
    dtype = str(np.dtype(ex.dtype))
    from erg_jax import provenance

    device = provenance.device_info()
    spec = {"people": True, "event": event, "method": method, "seed": seed, "n": n, "mismatch": space.mismatch,
            "weights": list(space.weights), "coordinates": space.coordinates,
            "population": lam if method == "cmaes" else None, "sigma0": sigma0 if method == "cmaes" else None,
            **({"search": cmaes.ENGINE} if method == "cmaes" else {}),
            **({"restarts": restarts} if method == "cmaes" and restarts else {}),
            **({"adversary": adversary.record(d)} if method == "ce" else {})}
    store_plan = evaluate.Plan(1, n, rows, n_chunks, pl.devices, pl.bytes_per_rollout, pl.budget)
    fp = store.fingerprint(files.jsonable(spec), cfg, store_plan, ex.backend, dtype,
                           device["device_kind"], source="falsify spec", extra={"first points": draws})
    score = "harm_margin"
    folder.start(fp, {
        "command": store.FALSIFY,
        "config": cfg.source,
        "overrides": overrides,
        "cleared": [],
        "resolved_base": cfg.as_dict(),
        "method": method,
        "seed": seed,
        "n": n,
        "people": {"event": event, "rule": people.EVENTS[event][1], "score": people.EVENTS[event][0],
                   "weights": list(space.weights), "mismatch": space.mismatch, "mismatch_seed": mismatch_seed,
                   "dimension": d, "coordinates": space.coordinates},
        "search": {**adversary.record(d), "generations": n_chunks, "last_generation_kept": n - (n_chunks - 1) * lam}
                  if adversary is not None else None,
        "guarded": guarded,
        "parameters": {},
        "human": None,
        "backend": ex.backend,
        "dtype": dtype,
        "plan": {**store_plan.record(), "evaluate_chunk": inner},
        **provenance.stamp(),
    }, n_chunks, rows, n, quiet=quiet, after_chunk=lambda i: _after_chunk(i))
    say = printer(quiet)
    say(f"erg-jax falsify {cfg.name} --people: {method}, {n} people x model error (d = {d}) of "
        f"{cfg.scenario['duration']:g} s for {event} ({people.EVENTS[event][0]} < 0), {n_chunks} chunk(s) of {rows} "
        f"({ex.backend} plant, the config's true robot); {len(folder.done)} chunk(s) already done")

    def evaluate_at(u, idx):
        m = space.evaluate(params, u, idx, chunk=inner)
        m = {k: np.asarray(v)[0] for k, v in m.items()}
        extra = {"u": np.asarray(u, np.float64), score: people.scores(m, event, guarded),
                 "violation": people.harmed(m, event, guarded), **space.columns(u)}
        return m, extra

    search(folder, method, n, rows, lam, d, seed, evaluate_at, score, say, adversary)
    merged = folder.merged()
    cols = report.write_table(out, {}, merged, n, None)
    margin = np.asarray(merged[score], np.float64)
    viol = np.asarray(merged["violation"], bool)
    worst = int(np.argmin(np.where(np.isnan(margin), -np.inf, margin)))
    hits = np.flatnonzero(viol)
    f = {"config": cfg.source, "overrides": overrides, "method": method, "seed": seed, "n": n, "people": True,
         "event": event, "rule": people.EVENTS[event][1], "score": people.EVENTS[event][0],
         "space": {"dimension": d, "weights": list(space.weights), "mismatch": space.mismatch},
         "search": folder.manifest["search"], "guarded": guarded,
         "violation": stats.rate(int(viol.sum()), n),
         "worst": {"harm_margin": float(margin[worst]), "scenario": worst,
                   "point": {k.removeprefix("u."): float(np.asarray(v)[worst]) for k, v in cols.items()
                             if k.startswith("u.")}},
         "first_violation_after": int(hits[0]) + 1 if hits.size else None,
         "first_violation_rule": "rollouts evaluated until the first harmed one (its index in evaluation order + 1; for "
                                 "cmaes the order of the generations), None without one",
         "nonfinite": int(np.asarray(merged["nonfinite"], bool).sum())}
    report.write_summary(out, cols, {}, {"falsify": f})
    _plot(out, margin, viol, method, f"{people.EVENTS[event][0]} (< 0: {event})", f"people harmed ({event})")
    folder.manifest["timings"] = {"this_call_s": time.perf_counter() - t_start,
                                  "chunks_s": float(sum(folder.manifest["chunk_seconds"].values())),
                                  "note": "chunk seconds include each chunk's compilation on first use"}
    folder.finish()
    say(f"  wrote {out}/ (manifest.json, metrics.parquet, summary.json, plots)")
    return {**f, "out": str(out)}


def _after_chunk(i: int) -> None:
    """Hook called after each chunk is on disk (tests interrupt a run here)."""


def search(folder, method: str, n: int, rows: int, lam: int, d: int, seed: int, evaluate_at, score: str, say,
           adversary: "searchers.Adversary | None" = None) -> None:
    """The falsifiers' search on the unit cube [0, 1]^d, into the started ``folder``
    (:class:`erg_jax.batch.results.store.ChunkedRun`): ``random``, chunk i the points of rows i·rows ..
    from the per-index streams (seed, i) (:func:`erg_jax.batch.cube.streams`; a short last
    chunk padded with its first point, kept short); ``cmaes`` or ``ce``, chunk g generation g of
    λ = ``lam`` candidates of ``adversary`` (:mod:`erg_jax.batch.adversary.searchers`; by default
    CMA-ES from the centre, σ = :data:`SIGMA0`), told the chunk column ``score`` (minimised;
    non-finite: the worst). A resumed search replays its stored generations (refused if it would
    draw other candidates). ``evaluate_at(u, idx)`` → (metrics, extra columns) of points u with
    global indices idx, one batched evaluation."""

    def keep(i, m, extra, rows_i, seconds, more=None):
        folder.keep(i, {**{k: v[:rows_i] for k, v in m.items()}, **{k: v[:rows_i] for k, v in extra.items()},
                        **(more or {})}, seconds)

    try:
        if method == "random":
            for i in folder.todo:
                t0 = time.perf_counter()
                idx = np.arange(i * rows, min(n, (i + 1) * rows))
                full = np.concatenate([idx, np.full(rows - idx.size, idx[0])])  # pad with the chunk's first point
                m, extra = evaluate_at(cube.streams(seed, full, d), full)
                keep(i, m, extra, idx.size, time.perf_counter() - t0)
            return
        n_chunks = -(-n // lam)
        adversary = adversary or searchers.Adversary(method, lam)
        cma = adversary.search(d, n_chunks, seed)
        for g in range(n_chunks):
            x = cma.ask()
            kept = min(lam, n - g * lam)
            if g in folder.done:
                if not np.array_equal(folder.done[g]["x"], x[:kept]):
                    raise ErgJaxError(f"{folder.out}: cannot --resume: generation {g}'s stored candidates differ from "
                                      f"those CMA-ES draws again here; --force to start again")
                margin = np.asarray(folder.done[g][score], np.float64)
            else:
                t0 = time.perf_counter()
                m, extra = evaluate_at(x, np.arange(g * lam, (g + 1) * lam))
                margin = np.asarray(extra[score], np.float64)
                keep(g, m, extra, kept, time.perf_counter() - t0, {"x": x[:kept], "search.generation": np.full(kept, g)})
            if g < n_chunks - 1:  # the last generation's ranking would feed no one
                if margin.size < lam:  # a resumed last-but-one generation is whole: never short
                    raise ErgJaxError(f"{folder.out}: generation {g} holds {margin.size} of {lam} candidates")
                cma.tell(x, margin)
    except KeyboardInterrupt:
        folder.interrupted("the same command with --resume", say)
        raise


def _write_results(out: pathlib.Path, man: dict, merged: dict, guarded: list[str]) -> dict:
    """metrics.parquet, summary.json (``falsify``: the rate, the worst world, ...) and the plots."""
    n = man["n"]
    cols = report.write_table(out, {}, merged, n, None)
    viol = np.asarray(merged["violation"], bool)
    margin = np.asarray(merged["guarded_margin"], np.float64)
    key = np.where(np.isnan(margin), -np.inf, margin)  # a non-finite rollout is the worst
    worst = int(np.argmin(key))
    per_class = np.asarray(merged["plant_margins"])[worst]
    binding = min(guarded, key=lambda k: per_class[VIOLATIONS.index(k)])
    first = np.flatnonzero(viol)
    world = {k.removeprefix("world."): float(np.asarray(v)[worst]) for k, v in cols.items() if k.startswith("world.")}
    f = {
        "config": man["config"], "overrides": man["overrides"], "method": man["method"], "seed": man["seed"],
        "n": n, "ranges_file": man["ranges_file"], "guarded": guarded, "worlds": worlds.GENERATOR,
        "layout": man["layout"], "search": man["search"],
        "rule": "a world violates where any limit the config's DSM guards is exceeded (violation_* > 0) at a 1 kHz "
                "plant step, or its rollout goes non-finite",
        "violation": stats.rate(int(viol.sum()), n),
        "by_class": {k: int((np.asarray(merged[k]) > 0).sum()) for k in guarded},
        "unguarded_by_class": {k: int((np.asarray(merged[k]) > 0).sum()) for k in VIOLATIONS if k not in guarded},
        "nonfinite": int(np.asarray(merged["nonfinite"], bool).sum()),
        **({"robot": man["robot"]} if "robot" in man else {}),
        **({"mismatch": man["mismatch"]} if man.get("mismatch") else {}),
        "worst": {"guarded_margin": float(margin[worst]), "class": binding, "scenario": worst, "world": world,
                  **({"mismatch": {k.removeprefix("mismatch."): float(np.asarray(v)[worst]) for k, v in cols.items()
                                   if k.startswith("mismatch.")}} if man.get("mismatch") else {})},
        "first_violation_after": int(first[0]) + 1 if first.size else None,
        "first_violation_rule": "rollouts evaluated until the first violating one (its index in evaluation order + 1; "
                                "for cmaes the order of the generations), None without a violation",
    }
    report.write_summary(out, cols, {}, {"falsify": f})
    _plot(out, margin, viol, man["method"])
    return f


def _plot(out: pathlib.Path, margin: np.ndarray, viol: np.ndarray, method: str,
          label: str = "guarded plant margin (1; < 0: violation)", what: str = "worlds violate") -> None:
    """falsify.png: the guarded margin's distribution, and against the rollout's index with its
    running minimum (how fast the search closed in)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fin = np.isfinite(margin)
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    v = margin[fin]
    axes[0].hist(v, bins=30 if v.size and np.ptp(v) > 1e-12 else 1)
    axes[0].axvline(0.0, color="r", lw=1)
    axes[0].set_xlabel(label)
    axes[0].set_title(f"{int(viol.sum())} of {viol.size} {what}", fontsize=9)
    idx = np.arange(1, margin.size + 1)
    axes[1].scatter(idx[fin], v, s=4, alpha=0.5, c=np.where(viol[fin], "r", "C0"))
    running = np.minimum.accumulate(np.where(fin, margin, -np.inf))
    axes[1].plot(idx, running, "k-", lw=1, label="smallest so far")
    axes[1].axhline(0.0, color="r", lw=1)
    axes[1].set_xlabel(f"rollout ({method} order)")
    axes[1].set_ylabel(label.split(" (")[0])
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "falsify.png", dpi=110)
    plt.close(fig)


def summary_lines(f: dict) -> list[str]:
    """The short summary the command prints."""
    if f.get("people"):
        w, first = f["worst"], f["first_violation_after"]
        return [
            (f"erg-jax falsify {f['config']} --people ({f['method']}, seed {f['seed']}): {f['violation']['count']} of "
             f"{f['n']} people x model error harmed by {f['event']}: {stats.format_rate(f['violation'], 4)} "
             f"({f['violation']['method']}; a search's rate is no estimate of how often)"),
            (f"  worst {f['score']} {w['harm_margin']:.4g} at scenario {w['scenario']}; first harm: "
             + ("none" if first is None else f"after {first} rollouts")),
            f"  wrote {f['out']}/ (erg-jax report / viz / replay read it)",
        ]
    w = f["worst"]
    first = f["first_violation_after"]
    by = ", ".join(f"{k.removeprefix('violation_')} {v}" for k, v in f["by_class"].items() if v) or "none"
    return [
        (f"erg-jax falsify {f['config']} ({f['method']}, seed {f['seed']}): {f['violation']['count']} of {f['n']} "
         f"static worlds violate a limit the DSM guards: {stats.format_rate(f['violation'], 4)} "
         f"({f['violation']['method']})"),
        f"  by class: {by}" + (f"; non-finite rollouts: {f['nonfinite']}" if f["nonfinite"] else ""),
        (f"  worst guarded margin {w['guarded_margin']:.4g} ({w['class'].removeprefix('violation_')}) in world "
         f"{w['scenario']}; first violation: " + ("none" if first is None else f"after {first} rollouts")),
        f"  wrote {f['out']}/ (erg-jax report / viz / replay read it)",
    ]
