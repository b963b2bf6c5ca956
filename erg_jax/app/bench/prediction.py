"""``erg-jax bench --workload prediction``: the DSM's prediction alone, in each prediction form.

``dsm.margin`` vmapped over random arms (the 100-step scan and the last sample, the sweep
workload's constraint set) in each form of :data:`erg_jax.law.params.PREDICTION_FORMS` side by
side: what the kernel changes, without the plant and the metrics around it. Writes
``<date>-<device>-prediction.json``.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from erg_jax import files
from erg_jax.app.bench import harness as bench, workloads

__all__ = ["main"]


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), batches=None, repeats: int = 5,
         equality_batch: int = 1024) -> dict:
    """The float64 terms' largest difference from the array form on ``equality_batch`` arms
    (on an accelerator also each form in float32 against the float64 array form), then
    predicted steps/s at each batch (float32 on an accelerator). Writes
    ``<date>-<device>-prediction.json`` after every figure."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from erg_jax import config as config_lib
    from erg_jax.law import dsm
    from erg_jax.law import settings as settings_lib
    from erg_jax.law.params import PREDICTION_FORMS, Obstacles

    jax.config.update("jax_enable_x64", True)  # the equality rows are float64
    on_accel = jax.default_backend() != "cpu"
    batches = batches or ([65536, 262144] if on_accel else [64, 1024])
    dtype = jnp.float32 if on_accel else jnp.float64
    cfg = config_lib.load(workloads.EXP6_CONFIG, [o for o in workloads.SWEEP_OVERRIDES
                                                 if o.startswith(("scenario.walls", "erg."))])
    result = {**bench.header(),
              "workload": "dsm.margin vmapped over random arms (q ~ q0 + N(0, 0.2), q̇ ~ N(0, 0.5), q_v ~ q0 + N(0, 0.3)): "
                          "the 100-step prediction and the last sample, in each prediction form; Exp 6's constraint "
                          "set with one wall, the head sphere, two arm capsules, link capsules",
              "equality": [], "rows": []}
    path = bench.result_path(out_dir, result, "-prediction")
    (normal, offset), (center, radius), arms = workloads.WALL, workloads.HEAD, workloads.ARMS

    def setup(dt, b):
        params, structure = settings_lib.law(cfg.controller, dt)
        f = lambda x: jnp.asarray(x, dt)  # noqa: E731
        obs = Obstacles(wall_normal=f([normal]), wall_offset=f([offset]), sphere_center=f([center]),
                        sphere_radius=f([radius]), capsule_start=f([a[0] for a in arms]),
                        capsule_end=f([a[1] for a in arms]), capsule_radius=f([a[2] for a in arms]))
        rng = np.random.default_rng(0)
        q0 = np.asarray(workloads.START_Q)
        states = [f(q0 + 0.2 * rng.standard_normal((b, 7))), f(0.5 * rng.standard_normal((b, 7))),
                  f(q0 + 0.3 * rng.standard_normal((b, 7)))]
        return params, structure, obs, states

    def compiled(params, structure, obs, form):
        s = dataclasses.replace(structure, prediction_form=form)
        return jax.jit(jax.vmap(lambda q, qd, qv: dsm.margin(params, s, q, qd, qv, obs).terms))

    def record(key, row):
        result[key].append(row)
        print(json.dumps(row)[:400], flush=True)
        files.write_json(path, result)

    params, structure, obs, states = setup(jnp.float64, equality_batch)
    terms = {}
    for name in PREDICTION_FORMS:
        try:
            t0 = time.perf_counter()
            terms[name] = np.asarray(compiled(params, structure, obs, name)(*states))
            row = {"form": name, "batch": equality_batch, "dtype": terms[name].dtype.name,
                   "compile_plus_run_s": time.perf_counter() - t0,
                   "max_abs_diff_from_array": float(np.max(np.abs(terms[name] - terms["array"]))),
                   "max_abs_term": float(np.max(np.abs(terms["array"])))}
        except Exception as e:  # noqa: BLE001  (a form that cannot be built here is named, the others still run)
            row = {"form": name, "error": f"{type(e).__name__}: {str(e)[:2000]}"}
        record("equality", row)
    if on_accel and "array" in terms:  # each form in float32 (what the accelerator runs) against the float64 law
        params32, structure32, obs32, states32 = setup(jnp.float32, equality_batch)
        scale = np.maximum(np.abs(terms["array"]), 1.0)
        for name in PREDICTION_FORMS:
            try:
                t0 = time.perf_counter()
                t32 = np.asarray(compiled(params32, structure32, obs32, name)(*states32), np.float64)
                rel = np.abs(t32 - terms["array"]) / scale
                row = {"form": name, "batch": equality_batch, "dtype": "float32", "against": "array, float64",
                       "compile_plus_run_s": time.perf_counter() - t0, "max_rel_diff": float(np.max(rel)),
                       "p99_rel_diff": float(np.quantile(rel, 0.99)), "relative_to": "max(|term|, 1)"}
            except Exception as e:  # noqa: BLE001
                row = {"form": name, "dtype": "float32", "error": f"{type(e).__name__}: {str(e)[:2000]}"}
            record("equality", row)
    for b in batches:
        params, structure, obs, states = setup(dtype, b)
        for name in PREDICTION_FORMS:
            try:
                fn = compiled(params, structure, obs, name)
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*states))
                first = time.perf_counter() - t0
                med = float(np.median(bench.timeit(fn, *states, repeats=repeats, warmup=0)))
                row = {"form": name, "batch": b, "dtype": jnp.dtype(dtype).name, "compile_plus_first_s": first,
                       "median_s": med, "repeats": repeats, "predicted_steps_per_s": b * structure.n_pred / med}
            except Exception as e:  # noqa: BLE001  (e.g. out of memory at the largest batch)
                row = {"form": name, "batch": b, "error": f"{type(e).__name__}: {str(e)[:2000]}"}
            record("rows", row)
    print(f"wrote {path}")
    return result
