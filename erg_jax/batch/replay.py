"""Re-simulation of one stored rollout from a results folder's manifest alone.

It reads folders, so it sits above the runners that write them: a sweep's
(:mod:`erg_jax.batch.sweep`), a falsifier's (:mod:`erg_jax.batch.adversary.falsify`) and an
estimator's (:mod:`erg_jax.batch.adversary.estimate`). ``erg-jax replay`` and the
recordings of ``erg-jax viz`` call :func:`replay`.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from erg_jax.batch.results import store
from erg_jax.errors import ErgJaxError, InputError
from erg_jax.fields import Checker

__all__ = ["replay"]


def replay(folder, param_set: int, scenario: int, backend=None, overrides=()):
    """Re-simulate one rollout of a sweep's or a falsifier's folder alone, from
    its manifest: (experiment with this rollout's parameters, world (its drawn model error
    applied), key, record, metrics as JSON). The same setting and seed give the stored
    metrics (tested). ``overrides`` (``--set`` strings; a falsifier's static worlds only):
    the same world, start, references, obstacles and model error under another setting,
    judged as the run judged it (what a margin does to a stored worst case)."""
    import jax

    from erg_jax.batch import evaluate, sections, sweep
    from erg_jax.sim import metrics, rollout

    folder = pathlib.Path(folder)
    man = store.manifest(folder, store.RESULTS + (store.ESTIMATE,))
    overrides = list(overrides)
    if overrides and not (man["command"] == store.FALSIFY and not man.get("people")):
        raise InputError("--set", overrides, f"{folder} is not a falsifier's run of static worlds: replay under "
                         "another setting is for those only (a sweep's setting is its parameter set)")
    if man["command"] == store.ESTIMATE:
        return _people(folder, man, param_set, scenario, backend)
    if man["command"] == store.FALSIFY:
        if man.get("people"):
            return _people(folder, man, param_set, scenario, backend)
        return _falsify(folder, man, param_set, scenario, backend, overrides)
    given = man.get("command_line") or {}  # the sweep's --set and --people, as it was run
    sw = sweep.loads(man["sweep"], man["sweep_file"], given.get("overrides", ()), given.get("people"))
    vals = {k: np.asarray(v) for k, v in man["parameters"].items()}
    n_params = len(next(iter(vals.values())))
    n_scen = man["plan"]["scenarios"]
    if not 0 <= param_set < n_params:
        raise ErgJaxError(f"param_set = {param_set}: must be in 0..{n_params - 1}")
    if not 0 <= scenario < n_scen:
        raise ErgJaxError(f"scenario = {scenario}: must be in 0..{n_scen - 1}")
    one = {k: v[param_set:param_set + 1] for k, v in vals.items()}
    cfg, ex, params, tracks, keys = sweep.build(sw, one, backend or man.get("backend"))
    p = jax.tree.map(lambda x: x[0], params)
    drawn = sections.mismatch_draws(sw.mismatch, sw.human, ex.t_erg) or {}
    world = evaluate.world_of(ex, tracks, {k: jax.numpy.asarray(v) for k, v in drawn.items()},
                              evaluate.true_robot(ex) if drawn else None, scenario)
    key = jax.random.key(scenario) if keys is None else keys[scenario]
    rec = jax.jit(rollout.rollout, static_argnums=3)(p, world, key, ex.shape)
    m = metrics.to_json(metrics.summarize(rec, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg,
                                          ex.body_mass, ex.energy_limit, cfg.metrics["moving_threshold"]))
    return dataclasses.replace(ex, params=p), world, key, rec, m


def _falsify(folder, man, param_set: int, scenario: int, backend=None, overrides=()):
    """World ``scenario`` of a falsifier's folder (``param_set`` must be 0: the config's own
    setting): as :func:`replay`, the metrics with the world's guarded_margin and violation.
    The config file must still resolve to the recorded config. A random run's world is
    rebuilt from its stream where the chunk is gone (results folders are kept without their
    chunks); ``overrides`` simulate it under another setting (the world built as the run built it)."""
    import jax

    from erg_jax import config
    from erg_jax.batch import cube, evaluate
    from erg_jax.batch.adversary import worlds
    from erg_jax.sim import metrics, rollout
    from erg_jax.sim import mismatch as mismatch_lib
    from erg_jax.sim.rollout import VIOLATIONS

    n = man["n"]
    if param_set != 0:
        raise ErgJaxError(f"param_set = {param_set}: must be in 0..0 (a falsifier's run has the config's own setting)")
    if not 0 <= scenario < n:
        raise ErgJaxError(f"scenario = {scenario}: must be in 0..{n - 1}")
    cfg = config.load(man["config"], man["cleared"] + man["overrides"])
    sim_cfg = cfg if not overrides else config.load(man["config"], man["cleared"] + man["overrides"] + list(overrides))
    if json.loads(json.dumps(cfg.as_dict(), default=str)) != man["resolved_base"]:
        raise ErgJaxError(f"{folder}: {man['config']} with {man['overrides']} no longer resolves to the config the run "
                          f"recorded (manifest.json's resolved_base): it was edited since")
    rng = worlds.RANGES.validate({k: v for k, v in man["ranges"].items() if v is not None}, Checker(f"{folder}/manifest.json"))
    layout = worlds.Layout(**{k: man["layout"][k] for k in ("references", "walls", "spheres", "capsules")})
    ex = config.experiment(cfg, backend or man["backend"])
    sim = ex if not overrides else config.experiment(sim_cfg, backend or man["backend"])
    rows = man["plan"]["chunk"]
    i = scenario // rows
    path = store.chunk_path(folder, i)
    if path.is_file():
        u = np.asarray(store.read_chunk(path, min(rows, n - i * rows))["u"], np.float64)
    elif man["method"] == "random":  # world k's point is the stream (seed, k)'s alone: no chunk needed
        u = cube.streams(man["seed"], range(i * rows, min(n, (i + 1) * rows)), man["layout"]["dimension"])
    else:  # a searched world is its point: metrics.parquet's u.* columns (falsify.unit_columns)
        u = _stored_points(folder, path, scenario, range(i * rows, min(n, (i + 1) * rows)), man["layout"]["dimension"])
    u = np.concatenate([u, np.repeat(u[:1], rows - u.shape[0], axis=0)])  # the chunk as it was generated
    w = worlds.generator(ex, rng, layout)(u)
    j = scenario - i * rows
    own = {k: jax.tree.map(lambda x: x[j], w[k]) for k in ("q0", "ref_q", "ref_start", "obstacles")}
    spec = man.get("mismatch")
    drawn = {}
    if spec:  # the world's model-error draw, as falsify.evaluate_worlds gives world k draw k (stream 0)
        drawn = {k: jax.numpy.asarray(v)[0] for k, v in
                 mismatch_lib.from_unit(spec, mismatch_lib.unit_at(spec, np.asarray([scenario]), 0), ex.t_erg).items()}
    world = evaluate.world_with(sim, None, drawn, evaluate.true_robot(sim) if drawn else None, own)
    key = jax.random.key(scenario)
    ex = sim
    rec = jax.jit(rollout.rollout, static_argnums=3)(ex.params, world, key, ex.shape)
    s = metrics.summarize(rec, w["ref_start"][j], cfg.metrics["target_tolerance"], ex.t_erg, None, None,
                          cfg.metrics["moving_threshold"])  # static obstacles: no body regions (as evaluate)
    m = metrics.to_json(s)
    guarded = man["guarded"]
    margins = np.asarray(s["plant_margins"])
    m["guarded_margin"] = float(min(margins[VIOLATIONS.index(k)] for k in guarded))
    m["violation"] = bool(any(m[k] > 0 for k in guarded) or m["nonfinite"])
    k = int(np.shape(world.obstacles.sphere_radius)[0] + np.shape(world.obstacles.capsule_radius)[0])
    inanimate = np.full(k, np.inf)  # the world's own obstacles: no body regions (as the evaluator judges them)
    return dataclasses.replace(ex, body_mass=inanimate, energy_limit=inanimate), world, key, rec, m


def _stored_points(folder, chunk_path, scenario: int, rows, dimension: int) -> np.ndarray:
    """(len(rows), d) unit-cube points of the worlds ``rows`` from metrics.parquet's ``u.*`` columns."""
    import pyarrow.parquet as pq

    names = [f"u.{j:02d}" for j in range(dimension)]
    table = pathlib.Path(folder) / "metrics.parquet"
    have = pq.read_schema(table).names if table.is_file() else []
    if not set(names) <= set(have):
        raise ErgJaxError(f"{chunk_path}: missing: world {scenario}'s chunk is not there and {table} has no u.* "
                          f"columns (a CMA-ES run before they were written keeps its worlds in its chunks only); "
                          f"--resume the run")
    t = pq.read_table(table, columns=["scenario", *names]).to_pydict()
    at = {int(s): k for k, s in enumerate(t["scenario"])}
    return np.asarray([[t[c][at[r]] for c in names] for r in rows], np.float64)


def _people(folder, man, param_set: int, scenario: int, backend=None):
    """Scenario ``scenario`` of a people falsifier's folder (``param_set`` 0): its person and
    model error rebuilt from the stored point (:mod:`erg_jax.batch.adversary.people`), judged as the run
    judged it; the metrics with its harm_margin and violation."""
    import jax

    from erg_jax import config
    from erg_jax.batch import evaluate
    from erg_jax.batch.adversary import people
    from erg_jax.sim import metrics, rollout

    n = man["n"]
    if param_set != 0:
        raise ErgJaxError(f"param_set = {param_set}: must be in 0..0 (a falsifier's run has the config's own setting)")
    if not 0 <= scenario < n:
        raise ErgJaxError(f"scenario = {scenario}: must be in 0..{n - 1}")
    cfg = config.load(man["config"], man["overrides"])
    if json.loads(json.dumps(cfg.as_dict(), default=str)) != man["resolved_base"]:
        raise ErgJaxError(f"{folder}: {man['config']} with {man['overrides']} no longer resolves to the config the run "
                          f"recorded (manifest.json's resolved_base): it was edited since")
    spec = man["people"]
    space = people.space(cfg, weights=spec["weights"], mismatch=spec["mismatch"], backend=backend or man["backend"])
    rows = man["plan"]["chunk"]
    i = scenario // rows
    path = store.chunk_path(folder, i)
    if not path.is_file():
        raise ErgJaxError(f"{path}: missing: scenario {scenario}'s chunk is not there; --resume the run")
    u = np.asarray(store.read_chunk(path, min(rows, n - i * rows))["u"], np.float64)[scenario - i * rows][None]
    ex = space.ex
    values = space.values(u)
    drawn = {k: jax.numpy.asarray(v) for k, v in (values or {}).items()}
    world = evaluate.world_of(ex, space.tracks(u), drawn, evaluate.true_robot(ex) if drawn else None, 0)
    key = jax.random.key(scenario)
    rec = jax.jit(rollout.rollout, static_argnums=3)(ex.params, world, key, ex.shape)
    s = metrics.summarize(rec, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg, ex.body_mass, ex.energy_limit,
                          cfg.metrics["moving_threshold"])
    m = metrics.to_json(s)
    guarded = man["guarded"]
    arrays = {k: np.asarray(v) for k, v in s.items()}
    m["harm_margin"] = float(people.scores(arrays, spec["event"], guarded))
    m["violation"] = bool(people.harmed(arrays, spec["event"], guarded))
    return ex, world, key, rec, m
