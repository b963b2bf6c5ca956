"""``erg-jax estimate``: how often a setting harms someone, estimated on the people × model-error cube.

    erg-jax estimate CONFIG [--set key=value ...] [--tuned FILE] [--event EVENT]
                     [--method ce|mc] [--n N] [--stages K] [--seed S] [--mismatch realistic|none]
                     [--mismatch-seed S] [--chunk C] [--out DIR] [--resume] [--force]

The probability of the harm (:data:`erg_jax.batch.adversary.people.EVENTS`; by default
``robot_moving_first_contact``, the safety case's count: docs/evidence.md) for a person and a model
error drawn as the sweeps and the tuner draw them (uniform on :mod:`erg_jax.batch.adversary.people`'s
cube), for the config's setting (with ``--tuned``, a tuned file's; with ``--set``, any):

- ``ce`` (default): adaptive importance sampling by the cross-entropy method
  (:mod:`erg_jax.batch.adversary.importance`): up to ``--stages`` stages of N points that move the
  proposal towards the harm by its score, then a final stage of N fresh points; every
  stage's harms, each weighted by its own proposal's likelihood ratio, give an unbiased
  estimate, its standard error and 95 % interval, the weights' effective sample size and
  the plain Monte Carlo rollouts that would give the same relative error (the final stage's
  own estimate beside it). Every stage is one batched evaluation.
- ``mc``: plain Monte Carlo, N uniform points (point i from the stream (seed, i)), the
  rate with its exact Clopper–Pearson interval: the reference the estimate is checked
  against; the same rollouts give every other harm's rate (``events``) and the
  performance (``performance``: tracking error, distance, time to target, t intervals), so
  a plain run is a setting's validation. Its summary also says what ``ce`` could have saved on the case
  (``ceiling``: :func:`erg_jax.batch.adversary.importance.ceiling`, the family's proposal fitted to
  these harms and measured on held-out points of the same run; no rollout more), so a plain
  run tells whether importance sampling pays before one is spent on it. ``erg-jax study
  importance-ceiling --folder F`` computes it for a finished plain folder.

The results folder is written chunk by chunk and resumes (:class:`erg_jax.batch.results.store.ChunkedRun`;
one chunk per stage, or per chunk of plain points): ``manifest.json``, ``metrics.parquet``
(every rollout, with its ``stage``, ``weight`` (likelihood ratio), ``harm_margin``, ``harm``
and point ``u.*``), ``summary.json`` (``estimate``: the figures above, how they were obtained,
each stage's level and proposal). ``erg-jax replay`` re-simulates any of its rollouts.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from erg_jax import files
from erg_jax.batch import cube, limits, stats
from erg_jax.batch.adversary import importance, people
from erg_jax.batch.results import store
from erg_jax.errors import InputError
from erg_jax.output import printer, results_folder

__all__ = ["run", "METHODS", "DEFAULT_N", "DEFAULT_STAGES", "summary_lines", "ceiling_of", "ceiling_of_points",
           "CEILING_FOLDS"]

METHODS = ("ce", "mc")
DEFAULT_N = 256
DEFAULT_STAGES = 4


def _check(n, stages, method, seed, chunk) -> None:
    if method not in METHODS:
        raise InputError("--method", method, f"must be one of {list(METHODS)}")
    for name, v, low in (("--n", n, 2), ("--stages", stages, 0), ("--seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise InputError(name, v, f"must be an integer >= {low}")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise InputError("--chunk", chunk, "must be a positive number of rollouts")


def run(config_path, overrides=(), *, event: str = "robot_moving_first_contact", method: str = "ce", n: int = DEFAULT_N,
        stages: int = DEFAULT_STAGES, seed: int = 0, mismatch: str | dict | None = "realistic", mismatch_seed: int = 0,
        weights=None, chunk: int | None = None, out=None, resume: bool = False, force: bool = False,
        quiet: bool = False, backend: str | None = None) -> dict:
    """Estimate P(``event``) for the config ``config_path`` (the module docstring) into the
    results folder ``out``; returns the summary's ``estimate`` part with ``out``. ``n``:
    points per stage (``ce``) or in all (``mc``)."""
    import jax

    from erg_jax import config, provenance
    from erg_jax.batch import evaluate

    _check(n, stages, method, seed, chunk)
    if event not in people.EVENTS:
        raise InputError("--event", event, f"must be one of {list(people.EVENTS)}")
    if method == "ce":
        importance.check_inputs(n, stages, importance.RHO, 1)
    overrides = list(overrides)
    cfg = config.load(config_path, overrides)
    guarded = limits.guarded(cfg.erg["dsm"])
    space = people.space(cfg, weights=weights, mismatch=mismatch, mismatch_seed=mismatch_seed, backend=backend)
    out = (results_folder("estimate", f"{cfg.name}-{event}-{method}-seed{seed}-n{n}") if out is None
           else pathlib.Path(out))
    folder = store.ChunkedRun(out, store.ESTIMATE, resume=resume, force=force)
    ex, d = space.ex, space.dim
    params = jax.tree.map(lambda x: x[None], ex.params)
    default = 16 if jax.default_backend() == "cpu" else n
    rows = n if method == "ce" else min(chunk or default, n)
    n_chunks = stages + 1 if method == "ce" else -(-n // rows)
    total = n_chunks * rows if method == "ce" else n
    probe = space.tracks(np.full((1, d), 0.5))
    pl = evaluate.plan(ex, 1, rows, jax.tree.map(lambda x: np.repeat(np.asarray(x), rows, axis=0), probe),
                       chunk=chunk or min(default, rows))
    dtype = str(np.dtype(ex.dtype))
    device = provenance.device_info()
    spec = {"event": event, "method": method, "n": n, "stages": stages if method == "ce" else None, "seed": seed,
            "mismatch": space.mismatch, "weights": list(space.weights), "coordinates": space.coordinates,
            "importance": {"alpha": importance.ALPHA, "rho": importance.RHO, "smoothing": importance.SMOOTHING,
                           "bins": importance.BINS, "prior": importance.PRIOR, "floor": importance.FLOOR,
                           "keep": importance.KEEP} if method == "ce" else None}
    store_plan = evaluate.Plan(1, total, rows, n_chunks, pl.devices, pl.bytes_per_rollout, pl.budget)
    fp = store.fingerprint(files.jsonable(spec), cfg, store_plan, ex.backend, dtype,
                           device["device_kind"], source="estimate spec")
    folder.start(fp, {
        "command": store.ESTIMATE, "config": cfg.source, "overrides": overrides, "resolved_base": cfg.as_dict(),
        "method": method, "seed": seed, "n": total, "event": event, "rule": people.EVENTS[event][1],
        "people": {"event": event, "rule": people.EVENTS[event][1], "score": people.EVENTS[event][0],
                   "weights": list(space.weights), "mismatch": space.mismatch, "mismatch_seed": mismatch_seed,
                   "dimension": d, "coordinates": space.coordinates},
        "spec": spec, "guarded": guarded, "parameters": {}, "human": None, "backend": ex.backend, "dtype": dtype,
        "plan": {**store_plan.record(), "evaluate_chunk": pl.chunk}, **provenance.stamp(),
    }, n_chunks, rows, total, quiet=quiet, after_chunk=lambda i: _after_chunk(i))
    say = printer(quiet)
    say(f"erg-jax estimate {cfg.name}: P({event}) by {method} over people x model error (d = {d}), "
        + (f"up to {stages} adaptation stage(s) and a final one of {n} rollouts" if method == "ce" else
           f"{n} uniform points") + f" of {cfg.scenario['duration']:g} s ({ex.backend} plant, the config's true robot)"
        + f"; {len(folder.done)} chunk(s) already done")
    t_start = time.perf_counter()
    score_key = "harm_margin"

    def evaluate_at(i, u, idx, weight=None):
        t0 = time.perf_counter()
        m = space.evaluate(params, u, idx, chunk=pl.chunk)
        m = {k: np.asarray(v)[0] for k, v in m.items()}
        score, harm = people.scores(m, event, guarded), people.harmed(m, event, guarded)
        folder.keep(i, {**m, "u": np.asarray(u, np.float64), score_key: score, "harm": harm,
                        "weight": np.ones(len(idx)) if weight is None else weight, "stage": np.full(len(idx), i),
                        **space.columns(u)}, time.perf_counter() - t0)
        return score, harm

    try:
        if method == "mc":
            for i in folder.todo:
                idx = np.arange(i * rows, min(total, (i + 1) * rows))
                evaluate_at(i, cube.streams(seed, idx, d), idx)
            every = {k: np.concatenate([folder.done[i][k] for i in range(n_chunks)]) for k in folder.done[0]}
            harm = np.asarray(every["harm"], bool)
            result = {"method": "plain Monte Carlo: uniform points of the cube, point i from the stream (seed, i)",
                      "rate": stats.rate(int(harm.sum()), total), "rollouts": total, "harms": int(harm.sum()),
                      # the same rollouts validate the setting: every harm's rate and the performance, with intervals
                      "events": {e: _with_bound(people.harmed(every, e, guarded)) for e in people.EVENTS},
                      "performance": {k: stats.mean(every[k]) for k in PERFORMANCE if k in every},
                      "ceiling": ceiling_of_points(every["u"], harm)}
        else:
            done = {t: (np.asarray(v[score_key], np.float64), np.asarray(v["harm"], bool))
                    for t, v in folder.done.items()}
            runs = importance.estimate(lambda t, u, w: evaluate_at(t, u, t * rows + np.arange(rows), w), d, n, stages,
                                       seed, done=done)
            result = importance.summary(runs)
            result["harms_in_all_stages"] = int(sum(s.harm.sum() for s in runs))
    except KeyboardInterrupt:
        folder.interrupted("the same command with --resume", say)
        raise
    kept = sorted(folder.done)
    merged = {k: np.concatenate([folder.done[i][k] for i in kept]) for k in folder.done[kept[0]]}
    _write(out, merged, {"estimate": {**result, "event": event, "plant": ex.backend, "rule": people.EVENTS[event][1],
                                      "score": people.EVENTS[event][0], "config": cfg.source,
                                      "overrides": overrides, "space": {"dimension": d,
                                                                        "weights": list(space.weights),
                                                                        "mismatch": space.mismatch}}})
    folder.manifest["timings"] = {"this_call_s": time.perf_counter() - t_start,
                                  "chunks_s": float(sum(folder.manifest["chunk_seconds"].values()))}
    folder.manifest["stages_run"] = kept
    folder.finish()
    say(f"  wrote {out}/ (manifest.json, metrics.parquet, summary.json)")
    return {**result, "event": event, "plant": ex.backend, "out": str(out)}


#: what a plain run also reports of its rollouts (mean and t interval)
PERFORMANCE = ("tracking_error_integral", "min_distance", "time_to_target_mean")
#: folds of the cross-validated ceiling (importance.ceiling); it needs this many harms at least
CEILING_FOLDS = 5


def _with_bound(events) -> dict:
    """:func:`stats.rate_of` with the exact one-sided upper 95 % bound for any count (the bound the tuner's
    constraints use: :func:`stats.one_sided`)."""
    r = stats.rate_of(events)
    return {**r, "upper95_one_sided": stats.one_sided(r["count"], r["n"])[1]}


def ceiling_of_points(u: np.ndarray, harm: np.ndarray, seed: int = 0) -> dict:
    """What importance sampling of :mod:`erg_jax.batch.adversary.importance`'s family could save on this
    case, measured on plain Monte Carlo points (:func:`importance.ceiling`); with fewer harms
    than folds, nothing to fit: says so."""
    if int(np.sum(harm)) < CEILING_FOLDS:
        return {"ratio_cross_validated": None, "why": f"{int(np.sum(harm))} harm(s): the {CEILING_FOLDS}-fold fit needs "
                                                      f"{CEILING_FOLDS} at least"}
    c = importance.ceiling(u, harm, folds=CEILING_FOLDS, seed=seed)
    best = max(c["by_rounds"].values(), key=lambda r: r["ratio_cross_validated"] or 0.0)
    return {"ratio_cross_validated": best["ratio_cross_validated"], "ratio_in_sample": best["ratio_in_sample"],
            **c}


def ceiling_of(folder) -> dict:
    """:func:`ceiling_of_points` of a finished ``--method mc`` folder, read from its metrics.parquet
    (the points ``u.*`` and ``harm``); an InputError names a folder that is not one."""
    import pyarrow.parquet as pq

    folder = pathlib.Path(folder)
    path = folder / "metrics.parquet"
    if not path.is_file():
        raise InputError("--folder", str(folder), "must be a finished erg-jax estimate folder (no metrics.parquet)")
    t = pq.read_table(path)
    cols = [c for c in t.column_names if c.startswith("u.")]
    if not cols or "harm" not in t.column_names:
        raise InputError("--folder", str(folder), "must be an erg-jax estimate folder (metrics.parquet has no u.* or "
                                                 "harm columns)")
    method = json.loads((folder / "manifest.json").read_text()).get("method") if (folder / "manifest.json").is_file() \
        else None
    if method != "mc":
        raise InputError("--folder", str(folder), f"must be a --method mc folder (its manifest says method {method!r}: "
                                                 "its points were not all drawn uniformly)")
    u = np.stack([t.column(c).to_numpy() for c in cols], axis=1)
    c = ceiling_of_points(u, t.column("harm").to_numpy().astype(bool))
    for r in c.get("by_rounds", {}).values():  # the adapted coordinates by name (u.person.start, ...)
        r["adapted_coordinates_per_fold"] = [[cols[i][2:] for i in fold] for fold in r["adapted_coordinates_per_fold"]]
    return {"folder": str(folder), **c}


def _write(out: pathlib.Path, merged: dict, summary: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from erg_jax.batch.results import report

    cols = report.columns({}, merged, merged["pair"].shape[0], None)
    table = pa.table({k: pa.array(np.asarray(v)) for k, v in cols.items()})
    files.write_with(out / "metrics.parquet", lambda fh: pq.write_table(table, fh))
    files.write_json(out / "summary.json", summary, default=float)


def _after_chunk(i: int) -> None:
    """Hook called after each chunk is on disk (tests interrupt a run here)."""


def summary_lines(r: dict) -> list[str]:
    """What the command prints."""
    plant = f", {r['plant']} plant" if r.get("plant") else ""
    if "rate" in r:
        rate = r["rate"]
        c = r.get("ceiling") or {}
        gain = (f"  importance sampling (this project's proposal family, fitted to these harms) would save "
                f"{c['ratio_cross_validated']:.2f}x per rollout, cross-validated on these points "
                f"({c['ratio_in_sample']:.2f}x in-sample, optimistic)" if c.get("ratio_cross_validated")
                else f"  importance sampling's ceiling: not measured ({c.get('why', 'no harm')})")
        others = [f"  {e}: {v['count']}/{v['n']}, exact one-sided upper 95 % {v['upper95_one_sided']:.4f}"
                  for e, v in r.get("events", {}).items()]
        perf = [f"  {k}: {stats.format_mean(v, 4)}, Student t 95 %" for k, v in r.get("performance", {}).items()]
        return [f"erg-jax estimate: P({r['event']}) = {stats.format_rate(rate, 4)} ({rate['method']}; plain Monte "
                f"Carlo, {r['rollouts']} rollouts{plant})", *others, *perf, gain, f"  wrote {r['out']}/"]
    lo, hi = r["ci95"]
    if not r["harms"]:  # no estimate to state: only the conservative bound, which at a small n says little
        return [f"erg-jax estimate: P({r['event']}): no harm in {r['rollouts']} importance-sampled rollouts "
                f"(effective sample size {r['ess']:.0f}{plant}); its conservative upper 95 % bound is {hi:.4g}",
                f"  wrote {r['out']}/"]
    speed = "" if r["speedup"] is None else f", {r['speedup']:.1f}x fewer rollouts than plain Monte Carlo would need"
    return [
        (f"erg-jax estimate: P({r['event']}) ≈ {r['estimate']:.4g} [{lo:.4g}, {hi:.4g}] (95 %, normal; importance "
         f"sampling, unbiased), relative error {r['relative_error']:.2f}, effective sample size {r['ess']:.0f} of "
         f"{r['rollouts']}{plant}"),
        (f"  {r['rollouts']} rollouts in {len(r['stages'])} stages ({r['harms']} harms, {r['harms_in_final_stage']} "
         f"in the final one); plain Monte Carlo would need {r['mc_rollouts_for_the_same_relative_error']:.0f} for the same relative "
         f"error{speed}"),
        f"  wrote {r['out']}/",
    ]
