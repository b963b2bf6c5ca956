"""``erg-jax bench --workload layout``: the compiled layouts of :data:`erg_jax.app.bench.workloads.LAYOUTS` side by side.

In one run: their float64 rollouts' differences from the first layout's,
``Controller.update`` latency of the layouts that change it, and the evaluator's
throughput on the sweep workload with each. Writes ``<date>-<device>-layout.json``.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from erg_jax import files
from erg_jax.app.bench import harness as bench, controller as bench_controller, sweep as bench_sweep, workloads
from erg_jax.errors import InputError

__all__ = ["chosen_layouts", "main"]

#: the layouts that change ``Controller.update`` (the others change only the evaluator)
_CONTROLLER_LAYOUTS = ("lu", "cholesky")
#: the layouts with a Pallas kernel: left out of the default on a CPU (interpret mode)
_INTERPRETED_LAYOUTS = ("kernel", "kernel/elementwise", "kernel/kernel")


def chosen_layouts(names, on_accel: bool) -> tuple[dict, list]:
    """(name → Layout, names left out) for ``--layouts``: the names given (checked), or by
    default all, except on a CPU the Pallas kernels' (interpret mode: minutes to compile,
    no figure of a kernel's speed)."""
    layouts = workloads.LAYOUTS
    if names:
        bad = [n for n in names if n not in layouts]
        if bad:
            raise InputError("--layouts", ",".join(bad), f"must be among {list(layouts)}")
        return {n: layouts[n] for n in names}, []
    if on_accel:
        return dict(layouts), []
    left_out = [n for n in layouts if n in _INTERPRETED_LAYOUTS]
    return {n: v for n, v in layouts.items() if n not in left_out}, left_out


def _rollout_difference(layouts: dict, duration: float) -> dict:
    """One Exp 6-like float64 rollout (one sampled person) in each layout: the largest
    differences of q, q_v, τ, Δ and the contact's effective mass from the first layout's."""
    import dataclasses

    import jax

    from erg_jax import config
    from erg_jax.sim import rollout as simulate

    recs, out = {}, {}
    for name, layout in layouts.items():
        try:
            base = workloads.sweep_experiment("float64", "jax", duration, layout.overrides, layout.solver)
            keys = jax.random.split(jax.random.key(7), 1)
            ex, tracks = config.with_people(base, keys)
            world = dataclasses.replace(ex.world, obstacles=jax.tree.map(lambda x: x[0], tracks))
            rec = jax.jit(lambda p, w, k, ex=ex: simulate.rollout(p, w, k, ex.shape))(ex.params, world, keys[0])
            recs[name] = {f: np.asarray(getattr(rec, f)) for f in ("q", "q_v", "tau_cmd", "delta", "contact_mass")}
        except Exception as e:  # noqa: BLE001  (a layout that cannot be built here is named, the others still run)
            out[name] = {"error": f"{type(e).__name__}: {str(e)[:2000]}"}
            print(f"layout {name}: {out[name]['error'][:300]}", flush=True)
    first = next(iter(recs), None)
    for name, r in recs.items():
        out[name] = {f"max_abs_diff_{f}": float(np.max(np.abs(r[f] - recs[first][f]))) for f in r}
    return {"against": first, "duration_s": duration, "dtype": "float64", "layouts": out}


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), batches=None, repeats: int = 1000,
         rounds: int = 2, duration: float = 1.0, names=None) -> dict:
    """The layouts named (:func:`chosen_layouts`) side by side in one run: their float64
    rollouts' differences, ``Controller.update`` latency (CPU-style single instance,
    ``rounds`` interleaved rounds) and the evaluator's throughput on the sweep workload
    (float32 on an accelerator) at each batch. Writes ``<date>-<device>-layout.json``
    after every figure."""
    import jax

    on_accel = jax.default_backend() != "cpu"
    layouts, left_out = chosen_layouts(names, on_accel)
    if left_out:
        print(f"layouts {', '.join(left_out)} left out on a CPU (Pallas interpret mode); name them with --layouts",
              flush=True)
    batches = batches or ([1024, 16384, 65536] if on_accel else [16])
    dtype = "float32" if on_accel else "float64"
    result = {**bench.header(), "layouts": {n: layout.what for n, layout in layouts.items()},
              "left_out": {n: "a Pallas kernel: interpret mode on a CPU (--layouts names it)" for n in left_out},
              "equality": None, "controller": [], "sweep": []}
    path = bench.result_path(out_dir, result, "-layout")
    result["equality"] = _rollout_difference(layouts, duration)
    print(json.dumps(result["equality"]), flush=True)
    files.write_json(path, result)
    if on_accel:  # the single-instance controller's latency is a CPU figure
        rounds, result["controller"] = 0, "not measured on an accelerator"
    for r in range(rounds):
        for name, layout in layouts.items():
            if name not in _CONTROLLER_LAYOUTS:
                continue
            row = bench_controller.controller_latency(repeats, "float64", solver=layout.solver)
            row.update(layout=name, round=r)
            result["controller"].append(row)
            print(json.dumps({k: row[k] for k in ("layout", "round", "compile_s", "update_median_ms",
                                                  "update_p99_ms")}), flush=True)
            files.write_json(path, result)
    for name, layout in layouts.items():
        done = list(result["sweep"])

        def save(rows, done=done, name=name):
            result["sweep"] = done + [dict(r, layout=name) for r in rows]
            files.write_json(path, result)

        if "error" in result["equality"]["layouts"].get(name, {}):
            continue  # it could not be built: its error is in "equality"
        try:
            save(bench_sweep.sweep_workload(dtype, "jax", batches, 1, duration, on_row=save, overrides=layout.overrides,
                                            solver=layout.solver))
        except Exception as e:  # noqa: BLE001  (e.g. out of memory at the largest batch: the rows so far are kept)
            result["sweep"].append({"layout": name, "error": f"{type(e).__name__}: {str(e)[:2000]}"})
            print(f"layout {name}: {type(e).__name__}: {str(e)[:300]}", flush=True)
            files.write_json(path, result)
    files.write_json(path, result)
    print(f"wrote {path}")
    return result
