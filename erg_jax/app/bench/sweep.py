"""``erg-jax bench --workload sweep``: the evaluator's throughput on the sweep workload.

Rollouts/s and predicted steps/s of :func:`erg_jax.batch.evaluate.evaluate` (metrics
included) against batch size on :func:`erg_jax.app.bench.workloads.sweep_experiment`, beside a
Python loop of single jitted rollouts (what a user without the evaluator does), for each
plant backend and each prediction / physics form. Writes ``<date>-<device>-sweep.json`` after
every row, so a run cut short keeps the rows it measured.

Each evaluator row says: ``compile_plus_first_run_s`` (the first call: plan, compile, run),
``compile_s`` (XLA's backend compiles within it), ``median_s`` of two more calls (every chunk),
``rollouts_per_s``, ``predicted_steps_per_s``, the plan (``chunk``, ``chunks``, its form), the
chunk program's own memory by XLA's buffer assignment (``chunk_program_bytes``: arguments +
outputs + temporaries − aliased; ``tracks_bytes`` of it the S people's tracks, read in place; and
per rollout, the rest over the chunk: independent of the rollout's length with the metrics as
running reductions) and the device's peak so far
(``device_peak_bytes``: the process's peak since it started, so within a form's rows, run from
the smallest batch up, the largest row's own; on a CPU the process's largest resident set). The
evaluator's rows hold O(batch) state, whatever the rollout's length; the loop's row holds one
rollout's record (a batch of one).
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from erg_jax import files
from erg_jax.app.bench import harness as bench, workloads
from erg_jax.errors import InputError

__all__ = ["sweep_workload", "main"]

#: how the evaluator's chunk computes the metrics: "running" (reductions in the rollout's scan
#: carry, what evaluate runs) or "record" (each rollout's record stacked, then summarized: what
#: an extra reduction needs, and how every chunk ran before the running form)
METRICS_FORMS = ("running", "record")


def sweep_workload(dtype: str, backend: str, batches, loop_n: int, duration: float = 10.0, on_row=None,
                   overrides=(), metrics_forms=("running",), solver: str = "auto") -> list[dict]:
    """Rollouts/s and predicted steps/s of ``evaluate`` (metrics included) against batch
    size, each batch in each of ``metrics_forms`` (:data:`METRICS_FORMS`), and the same rollouts
    as a Python loop of single jitted rollouts, on the sweep workload with config ``overrides``
    too and ``solver`` (``LawStructure.solver``). ``on_row(rows)`` after each figure (the caller saves them: a run cut short keeps what it
    measured)."""
    on_row = on_row or (lambda rows: None)
    import jax
    import jax.numpy as jnp

    from erg_jax import config
    from erg_jax.batch import evaluate
    from erg_jax.sim import metrics, rollout as simulate

    base = workloads.sweep_experiment(dtype, backend, duration, overrides, solver)
    rows = []
    n_upd, n_pred = base.shape.n_updates, base.shape.structure.n_pred
    for b, form in [(b, f) for b in batches for f in metrics_forms]:
        extra = evaluate.keep_record if form == "record" else None
        s = min(b, 16)
        p = b // s
        keys = jax.random.split(jax.random.key(b), s)
        ex, tracks = config.with_people(base, keys)
        params = evaluate.stack_params(ex.params, {"kappa_s": np.linspace(100.0, 200.0, p),
                                                   "zeta_c": np.linspace(0.3, 0.5, p)})
        times, compiles = [], []

        def timed(i, res, sec):
            times.append(sec)

        def listen(event, seconds, **kw):
            if event == "/jax/core/compile/backend_compile_duration":
                compiles.append(seconds)

        t0 = time.perf_counter()
        jax.monitoring.register_event_duration_secs_listener(listen)
        try:
            # what evaluate plans (remembered: planned once)
            pl = evaluate.plan(ex, p, s, tracks, chunk=p * s, record=extra is not None)
            out = evaluate.evaluate(ex, params, tracks, keys, chunk=pl.chunk, on_chunk=timed, extra=extra)
        finally:
            jax.monitoring.unregister_event_duration_listener(listen)
        first = time.perf_counter() - t0
        runs = []
        for _ in range(2):
            times.clear()
            evaluate.evaluate(ex, params, tracks, keys, chunk=pl.chunk, on_chunk=timed, extra=extra)
            runs.append(sum(times))  # every chunk of the batch
        med = float(np.median(runs))
        program = evaluate.chunk_program_bytes(ex, params, tracks, keys, pl, extra)
        rows.append({
            "what": f"evaluate: {p} parameter sets x {s} sampled people, rollouts of {duration:g} s with metrics ({form})",
            "plant_backend": backend, "dtype": dtype, "duration_s": duration, "batch": p * s,
            "compile_plus_first_run_s": first,
            "compile_s": float(sum(compiles)), "median_s": med, "rollouts_per_s": p * s / med,
            "predicted_steps_per_s": p * s * n_upd * n_pred / med, "chunk": pl.chunk, "chunks": pl.n_chunks,
            "metrics_form": pl.form, "chunk_program_bytes": program, "tracks_bytes": pl.shared_bytes,
            "chunk_program_bytes_per_rollout": None if program is None else (program - pl.shared_bytes) / pl.chunk,
            "all_finite": not bool(np.asarray(out["nonfinite"]).any()), **bench.peak_bytes(),
        })
        print(json.dumps(rows[-1]), flush=True)
        on_row(rows)

    # what a user without the evaluator does: one jitted single rollout, called in a loop
    keys = jax.random.split(jax.random.key(0), loop_n)
    ex, tracks = config.with_people(base, keys)
    body_mass, energy_limit = jnp.asarray(ex.body_mass, ex.dtype), jnp.asarray(ex.energy_limit, ex.dtype)
    sc0 = ex.world

    def single(params, obstacles, key):
        import dataclasses

        rec = simulate.rollout(params, dataclasses.replace(sc0, obstacles=obstacles), key, ex.shape)
        return metrics.summarize(rec, jnp.asarray(ex.ref_start), 0.05, ex.t_erg, body_mass, energy_limit, 0.02)

    fn = jax.jit(single)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(ex.params, jax.tree.map(lambda x: x[0], tracks), keys[0]))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(loop_n):
        jax.block_until_ready(fn(ex.params, jax.tree.map(lambda x, i=i: x[i], tracks), keys[i]))
    sec = time.perf_counter() - t0
    rows.append({
        "what": f"loop of {loop_n} single jitted rollouts of {duration:g} s with metrics (no evaluator)",
        "plant_backend": backend, "dtype": dtype, "duration_s": duration, "batch": 1, "loop_n": loop_n,
        "metrics_form": "record", "compile_plus_first_run_s": first,
        "median_s": sec / loop_n, "rollouts_per_s": loop_n / sec,
        "predicted_steps_per_s": loop_n * n_upd * n_pred / sec, **bench.peak_bytes(),
    })
    print(json.dumps(rows[-1]), flush=True)
    on_row(rows)
    return rows


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), batches=None, backends=("jax",),
         dtype: str | None = None, duration=10.0, loop_n: int | None = None,
         forms: tuple[str, ...] = ("array",), metrics_forms: tuple[str, ...] = ("running",)) -> dict:
    """The evaluator's throughput on the sweep workload for each plant backend and each
    ``plant.prediction_form`` in ``forms`` (the JAX plant only for forms other than array), at
    each rollout length of ``duration`` (s: one, or several measured one after the other into
    the same file), each batch in each of ``metrics_forms``, with a loop of single rollouts per
    row set; writes ``<date>-<device>-sweep.json`` after every figure. Bad forms or durations
    are named before anything compiles."""
    import jax

    from erg_jax.law.params import PREDICTION_FORMS
    from erg_jax.sim.step import FORMS as PHYSICS_FORMS

    backends = bench.plant_backends(backends)
    bad = [f for f in forms if f.partition("/")[0] not in PREDICTION_FORMS
           or f.partition("/")[2] not in ("",) + PHYSICS_FORMS]
    if bad or not forms:
        raise InputError("--forms", ",".join(forms), f"must be among {list(PREDICTION_FORMS)} (plant.prediction_form), "
                         f"each optionally with '/' and one of {list(PHYSICS_FORMS)} (plant.physics_form, default "
                         "array), comma-separated")
    if not metrics_forms or any(m not in METRICS_FORMS for m in metrics_forms):
        raise InputError("--metrics", ",".join(metrics_forms), f"must be among {list(METRICS_FORMS)}, comma-separated")
    durations = [float(d) for d in (duration if isinstance(duration, (list, tuple)) else [duration])]
    if not durations or any(not d > 0 for d in durations):
        raise InputError("--duration", ",".join(f"{d:g}" for d in durations),
                         "must be positive rollout lengths in seconds, comma-separated")
    for d in durations:
        workloads.sweep_config("float64", d)  # the workload's config checked before anything compiles
    on_accel = jax.default_backend() != "cpu"
    batches = batches or ([256, 1024, 4096, 16384] if on_accel else [16, 64])
    dtype = dtype or ("float32" if on_accel else "float64")
    loop_n = loop_n or (16 if on_accel else 4)
    lengths = ", ".join(f"{d:g} s" for d in durations)
    result = {
        **bench.header(),
        "workload": "Exp 6-like: moving pose reference (plate), sampled people (head sphere + upper-arm and forearm "
                    "capsules) + one wall, 7 link capsules, 1 kHz plant, 100 Hz ERG, n_pred = 100, dt_pred = 2 ms; "
                    f"{lengths} rollouts; metrics included ({', '.join(metrics_forms)})",
        "overrides_on_configs_exp6": workloads.SWEEP_OVERRIDES,
        "rows": [],
    }
    path = bench.result_path(out_dir, result, "-sweep")
    runs = [(b, "array") for b in backends if "array" in forms] + [("jax", f) for f in forms if f != "array"]
    for (backend, form), length in [(r, d) for d in durations for r in runs]:
        done = list(result["rows"])
        prediction, _, physics = form.partition("/")
        physics = physics or "array"

        def save(rows, done=done, prediction=prediction, physics=physics):
            result["rows"] = done + [dict(r, prediction_form=prediction, physics_form=physics) for r in rows]
            files.write_json(path, result)

        try:
            save(sweep_workload(dtype, backend, batches, loop_n, length, on_row=save,
                                overrides=(f"plant.prediction_form='{prediction}'", f"plant.physics_form='{physics}'"),
                                metrics_forms=metrics_forms))
        except Exception as e:  # noqa: BLE001  (e.g. out of memory at the largest batch: the rows so far are kept)
            result["rows"].append({"plant_backend": backend, "prediction_form": prediction, "physics_form": physics,
                                   "duration_s": length, "batch": None,
                                   "error": f"{type(e).__name__}: {str(e)[:2000]}"})
            print(f"{backend}/{form}, {length:g} s: {type(e).__name__}: {str(e)[:300]}", flush=True)
            files.write_json(path, result)
    result["best_by_duration"] = {f"{d:g}": _best(result["rows"], d) for d in durations}
    result["best"] = result["best_by_duration"][f"{durations[-1]:g}"]
    files.write_json(path, result)
    print(json.dumps(result["best_by_duration"], indent=2))
    print(f"wrote {path}")
    return result


def _best(rows, duration: float) -> dict | None:
    """The fastest evaluator row of one rollout length, beside its loop of single rollouts."""
    good = [r for r in rows if "error" not in r and r["duration_s"] == duration]
    batched = [r for r in good if r["batch"] > 1]
    if not batched:
        return None
    best = max(batched, key=lambda r: r["rollouts_per_s"])
    loop = [r for r in good if r["batch"] == 1 and r["plant_backend"] == best["plant_backend"]
            and r["prediction_form"] == best["prediction_form"] and r["physics_form"] == best["physics_form"]]
    return {
        "plant_backend": best["plant_backend"], "prediction_form": best["prediction_form"],
        "physics_form": best["physics_form"], "metrics_form": best["metrics_form"], "batch": best["batch"],
        "duration_s": duration, "rollouts_per_s": best["rollouts_per_s"],
        "predicted_steps_per_s": best["predicted_steps_per_s"],
        "speedup_over_loop": best["rollouts_per_s"] / loop[0]["rollouts_per_s"] if loop else None,
        "estimated_s_for_262144_rollouts": 262144 / best["rollouts_per_s"] * (10.0 / duration),
        "target_predicted_steps_per_s": 1e9, "target_s_for_262144_rollouts": 120,  # the targets of the sweep at scale
    }
