"""``erg-jax bench``: measure the control law; write ``results/bench/<date>-<device>.json``.

Figures (all on the Exp 1 constraint set: torque, joint range, joint speed,
Cartesian speed, terminal energy; 100-step prediction at 2 ms):

  (a) one ERG update (navigation field + DSM), single instance, jit-compiled:
      median and p99 latency, float32 and float64, measured side by side;
  (b) the ERG update vmapped over a batch of states, and one full 10 s
      closed-loop rollout (1 kHz plant, 100 Hz ERG) vmapped over a batch of
      parameter sets: predicted steps per second (batch × updates × 100 / s).

The plant backend of (b) is named in every row ("jax": MuJoCo's Euler step
reproduced in JAX; "mjx": mjx.step). Nothing here is a test: the numbers
are what this machine did today.
"""

from __future__ import annotations

import contextlib
import json
import pathlib
import re
import time

import numpy as np

from erg_jax import files
from erg_jax.errors import InputError
from erg_jax.sim.plant import BACKENDS

__all__ = ["main", "sweep_main", "controller_main", "plant_backends"]

EXP1_DSM = ("torque", "joint", "joint_speed", "ee_speed", "energy")


def plant_backends(text) -> tuple[str, ...]:
    """The backends of a comma-separated ``--backends`` value (or a sequence of names),
    checked against :data:`erg_jax.sim.plant.BACKENDS` before anything compiles."""
    names = tuple(x.strip() for x in text.split(",")) if isinstance(text, str) else tuple(text)
    for name in names:
        if name not in BACKENDS:
            raise InputError("--backends", name, f"not a plant backend; allowed: {', '.join(BACKENDS)}")
    if not names:
        raise InputError("--backends", text, f"must name at least one plant backend of {', '.join(BACKENDS)}")
    return names


def _timeit(fn, *args, repeats: int, warmup: int = 3):
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return np.asarray(times)


STEP1 = [0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75]
STEP2 = [0.18, 0.24, -0.85, -1.64, 0.14, 1.81, 0.85]


def _experiment(dtype: str, backend: str, duration: float = 10.0):
    """Exp 1 (the paper's values are the config defaults) as an Experiment."""
    from erg_jax import config as config_lib
    from erg_jax.law import robot

    refs = [{"time": 0.5, "q": STEP1}, {"time": 3.5, "q": STEP2}, {"time": 6.5, "q": robot.Q0.tolist()}]
    raw = {
        "name": "bench-exp1",
        "scenario": {"duration": duration, "references": [r for r in refs if r["time"] < duration]},
        "erg": {"dsm": list(EXP1_DSM), "nf": ["joint"]},
        "plant": {"dtype": dtype, "backend": backend},
    }
    return config_lib.build(config_lib.validate(raw), backend=backend)


def erg_update_latency(dtype: str, repeats: int) -> dict:
    """(a): one ERG update on one arm, a state mid-motion of Exp 1."""
    import jax
    import jax.numpy as jnp

    from erg_jax.law import governor
    from erg_jax.law.params import LawStructure

    ex = _experiment(dtype, "jax")
    s = LawStructure(dsm=EXP1_DSM, nf=("joint",), n_pred=100, t_erg=0.01)
    q = ex.world.q0
    q_r = ex.world.ref_q[0]
    q_v = q + 0.1 * (q_r - q)
    qd = 0.3 * jnp.ones_like(q)
    fn = jax.jit(lambda p, q, qd, qv, qr, o: governor.update(p, s, q, qd, qv, qr, o))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(ex.params, q, qd, q_v, q_r, ex.world.obstacles))
    compile_s = time.perf_counter() - t0
    t = _timeit(fn, ex.params, q, qd, q_v, q_r, ex.world.obstacles, repeats=repeats, warmup=20)
    return {
        "what": "one ERG update (NF + DSM, 100-step prediction), single instance",
        "dtype": dtype,
        "compile_s": compile_s,
        "repeats": repeats,
        "median_ms": float(np.median(t) * 1e3),
        "p99_ms": float(np.percentile(t, 99) * 1e3),
        "mean_ms": float(np.mean(t) * 1e3),
    }


def erg_update_batched(dtype: str, batches, repeats: int) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from erg_jax.law import governor
    from erg_jax.law.params import LawStructure

    ex = _experiment(dtype, "jax")
    s = LawStructure(dsm=EXP1_DSM, nf=("joint",), n_pred=100, t_erg=0.01)
    rows = []
    for b in batches:
        key = jax.random.key(b)
        q = ex.world.q0 + 0.05 * jax.random.normal(key, (b, 7), ex.dtype)
        qd = 0.3 * jax.random.normal(jax.random.fold_in(key, 1), (b, 7), ex.dtype)
        q_r = jnp.broadcast_to(ex.world.ref_q[0], (b, 7))
        q_v = q + 0.1 * (q_r - q)
        fn = jax.jit(jax.vmap(lambda q, qd, qv, qr: governor.update(ex.params, s, q, qd, qv, qr, ex.world.obstacles)))
        t0 = time.perf_counter()
        jax.block_until_ready(fn(q, qd, q_v, q_r))
        compile_s = time.perf_counter() - t0
        t = _timeit(fn, q, qd, q_v, q_r, repeats=repeats)
        med = float(np.median(t))
        rows.append({
            "what": "ERG update, vmapped over states", "dtype": dtype, "batch": b, "compile_s": compile_s,
            "median_s": med, "updates_per_s": b / med, "predicted_steps_per_s": b * 100 / med,
        })
    return rows


def rollout_batched(dtype: str, backend: str, batches, repeats: int, duration: float = 10.0,
                    unroll: int = 1) -> list[dict]:
    """(b): full closed-loop rollouts, vmapped over parameter sets (κ_τ spread)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from erg_jax.sim import rollout as simulate

    ex = _experiment(dtype, backend, duration)
    if unroll != 1:
        ex = dataclasses.replace(ex, shape=dataclasses.replace(
            ex.shape, structure=dataclasses.replace(ex.shape.structure, unroll=unroll)))
    rows = []
    for b in batches:
        params = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), ex.params)
        params = params.__class__(**{**vars(params), "kappa_tau": jnp.linspace(6.0, 12.0, b, dtype=ex.dtype)})
        axes = jax.tree.map(lambda _: 0, params)
        scenario = ex.world
        # close over the scenario: flattening an mjx.Model per call is slow on a CPU
        fn = jax.jit(jax.vmap(lambda p: simulate.rollout(p, scenario, jax.random.key(0), ex.shape), in_axes=(axes,)))
        t0 = time.perf_counter()
        rec = jax.block_until_ready(fn(params))
        compile_s = time.perf_counter() - t0
        ok = not bool(np.asarray(rec.nonfinite).any())
        t = _timeit(fn, params, repeats=repeats, warmup=0)
        med = float(np.median(t))
        n_upd = ex.shape.n_updates
        rows.append({
            "what": f"closed-loop rollout of {duration:g} s (1 kHz plant, 100 Hz ERG), vmapped over parameter sets",
            "plant_backend": backend, "dtype": dtype, "batch": b, "prediction_unroll": unroll, "compile_plus_first_run_s": compile_s,
            "median_s": med, "rollouts_per_s": b / med, "predicted_steps_per_s": b * n_upd * 100 / med,
            "plant_steps_per_s": b * n_upd * ex.shape.substeps / med, "all_finite": ok,
        })
    return rows


def _table(result: dict) -> str:
    dev = result["device"]
    lines = [f"Device: {dev['device_kind']} ({dev['backend']}), CPU {dev['cpu']} × {dev['cpu_count']}; "
             f"jax {result['versions']['jax']}; {result['date']}", ""]
    lines.append("| figure | backend | dtype | batch | median | p99 / throughput | compile |")
    lines.append("|---|---|---|---|---|---|---|")
    for r in result["erg_update_single"]:
        lines.append(f"| ERG update, single | — | {r['dtype']} | 1 | {r['median_ms']:.3f} ms | p99 {r['p99_ms']:.3f} ms "
                     f"| {r['compile_s']:.1f} s |")
    for r in result["erg_update_batched"]:
        lines.append(f"| ERG update, vmapped | — | {r['dtype']} | {r['batch']} | {r['median_s'] * 1e3:.2f} ms "
                     f"| {r['predicted_steps_per_s']:.3g} pred. steps/s | {r['compile_s']:.1f} s |")
    for r in result["rollout_batched"]:
        unroll = f", unroll {r['prediction_unroll']}" if r.get("prediction_unroll", 1) != 1 else ""
        lines.append(f"| {r['what'].split(' (')[0].replace('closed-loop rollout of ', '')} rollout, vmapped{unroll} | {r['plant_backend']} | {r['dtype']} | {r['batch']} | {r['median_s']:.2f} s "
                     f"| {r['predicted_steps_per_s']:.3g} pred. steps/s ({r['rollouts_per_s']:.3g} rollouts/s) "
                     f"| {r['compile_plus_first_run_s']:.1f} s |")
    return "\n".join(lines)


def device_tag(dev: dict) -> str:
    """The device part of a benchmark's file name: the device kind in lower case
    (``nvidia-h100-80gb-hbm3``), with ``x<N>`` for N accelerators (issue 17's
    ``<card>x<N>``; forced CPU devices are one CPU)."""
    kind = re.sub(r"[^A-Za-z0-9]+", "-", dev["device_kind"]).strip("-").lower() or dev["backend"]
    n = int(dev.get("device_count") or 1)
    return f"{kind}x{n}" if dev["backend"] != "cpu" and n > 1 else kind


def main(out_dir: pathlib.Path = pathlib.Path("results/bench"), quick: bool = False, batches=None,
         rollout_backends=("jax",), dtypes_batched=None, mjx_duration: float = 1.0) -> dict:
    import jax

    from erg_jax import provenance

    rollout_backends = plant_backends(rollout_backends)
    on_accel = jax.default_backend() != "cpu"
    dev = provenance.device_info()
    if batches is None:
        batches = [64, 512, 4096] if on_accel else ([1, 8] if quick else [1, 8, 32])
    upd_batches = sorted({1, *batches, *( [16384] if on_accel else [128])})
    dtypes_batched = dtypes_batched or (("float32",) if on_accel else ("float32", "float64"))
    repeats = 50 if quick else 500
    result = {
        "date": provenance.now_utc(),
        "device": dev,
        "versions": provenance.versions(),
        "git": provenance.git_commit(),
        "workload": "Exp 1 constraint set (torque, joint, joint speed, Cartesian speed, terminal energy), "
                    "n_pred = 100, dt_pred = 2 ms, T_erg = 10 ms, plant dt = 1 ms",
        "erg_update_single": [],
        "erg_update_batched": [],
        "rollout_batched": [],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    kind = device_tag(dev)
    path = out_dir / f"{result['date'][:10]}-{kind}.json"

    def save():
        files.write_json(path, result)

    for dt in ("float32", "float64"):
        result["erg_update_single"].append(erg_update_latency(dt, repeats))
        print(json.dumps(result["erg_update_single"][-1]), flush=True)
        save()
    for dt in dtypes_batched:
        for row in erg_update_batched(dt, upd_batches, max(5, repeats // 25)):
            result["erg_update_batched"].append(row)
            print(json.dumps(row), flush=True)
            save()
    for backend in rollout_backends:
        duration = 10.0 if backend == "jax" else mjx_duration
        for dt in dtypes_batched:
            for row in rollout_batched(dt, backend, batches, 3 if not quick else 1, duration):
                result["rollout_batched"].append(row)
                print(json.dumps(row), flush=True)
                save()
    if on_accel:  # variant side by side: unrolled prediction scan at the largest batch
        for row in rollout_batched("float32", "jax", batches[-1:], 3, 10.0, unroll=5):
            result["rollout_batched"].append(row)
            print(json.dumps(row), flush=True)
            save()
    result["table_markdown"] = _table(result)
    save()
    print(result["table_markdown"])
    print(f"wrote {path}")
    return result


# --------------------------------------------------------------------------- issue 4: the sweep workload

SWEEP_OVERRIDES = [
    "scenario.duration=10.0",
    "scenario.walls=[{normal=[-1.0, 0.0, 0.0], offset=0.4}]",  # behind the base: one wall to check
    "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']",
    "erg.nf=['joint','wall','sphere','cylinder']",
    "erg.link_radii=[0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112]",
    "human.start=0.0",
]


_EXTRA_OVERRIDES: list[str] = []


@contextlib.contextmanager
def _with_overrides(overrides):
    """Build :func:`sweep_experiment` with these config overrides too, inside the block."""
    before = list(_EXTRA_OVERRIDES)
    _EXTRA_OVERRIDES[:] = before + list(overrides)
    try:
        yield
    finally:
        _EXTRA_OVERRIDES[:] = before


def sweep_experiment(dtype: str, backend: str, duration: float = 10.0):
    """The evaluator's benchmark workload: Exp 6 (moving pose reference), 10 s, head sphere +
    two arm capsules (sampled people) + one wall, 7 link capsules, 100-step prediction."""
    from erg_jax import config as config_lib

    root = pathlib.Path(__file__).resolve().parents[2]
    over = [o for o in SWEEP_OVERRIDES if not o.startswith("scenario.duration")] + [
        f"scenario.duration={duration}", f"plant.dtype='{dtype}'"] + _EXTRA_OVERRIDES
    return config_lib.build(config_lib.load(root / "configs" / "exp6.toml", over), backend=backend)


def _peak_bytes():
    import resource

    import jax

    try:
        stats = jax.local_devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001
        stats = {}
    if "peak_bytes_in_use" in stats:
        return {"device_peak_bytes": int(stats["peak_bytes_in_use"])}
    return {"process_max_rss_bytes": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)}


def sweep_workload(dtype: str, backend: str, batches, loop_n: int, duration: float = 10.0, on_row=None) -> list[dict]:
    """Rollouts/s and predicted steps/s of ``evaluate`` (metrics included) against batch
    size, and the same rollouts as a Python loop of single jitted rollouts. ``on_row(rows)``
    after each figure (the caller saves them: a run cut short keeps what it measured)."""
    on_row = on_row or (lambda rows: None)
    import jax
    import jax.numpy as jnp

    from erg_jax import config
    from erg_jax.batch import evaluate
    from erg_jax.sim import metrics, rollout as simulate

    base = sweep_experiment(dtype, backend, duration)
    rows = []
    n_upd, n_pred = base.shape.n_updates, base.shape.structure.n_pred
    for b in batches:
        s = min(b, 16)
        p = b // s
        keys = jax.random.split(jax.random.key(b), s)
        ex, tracks = config.with_people(base, keys)
        params = evaluate.stack_params(ex.params, {"kappa_s": np.linspace(100.0, 200.0, p),
                                                   "zeta_c": np.linspace(0.3, 0.5, p)})
        times = []

        def timed(i, res, sec):
            times.append(sec)

        t0 = time.perf_counter()
        out = evaluate.evaluate(ex, params, tracks, keys, chunk=p * s, on_chunk=timed)
        first = time.perf_counter() - t0
        runs = []
        for _ in range(2):
            times.clear()
            evaluate.evaluate(ex, params, tracks, keys, chunk=p * s, on_chunk=timed)
            runs.append(times[0])
        med = float(np.median(runs))
        rows.append({
            "what": f"evaluate: {p} parameter sets x {s} sampled people, rollouts of {duration:g} s with metrics",
            "plant_backend": backend, "dtype": dtype, "batch": p * s, "compile_plus_first_run_s": first,
            "median_s": med, "rollouts_per_s": p * s / med, "predicted_steps_per_s": p * s * n_upd * n_pred / med,
            "all_finite": not bool(np.asarray(out["nonfinite"]).any()), **_peak_bytes(),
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
        "plant_backend": backend, "dtype": dtype, "batch": 1, "loop_n": loop_n, "compile_plus_first_run_s": first,
        "median_s": sec / loop_n, "rollouts_per_s": loop_n / sec,
        "predicted_steps_per_s": loop_n * n_upd * n_pred / sec, **_peak_bytes(),
    })
    print(json.dumps(rows[-1]), flush=True)
    on_row(rows)
    return rows


def sweep_main(out_dir: pathlib.Path = pathlib.Path("results/bench"), batches=None, backends=("jax",),
               dtype: str | None = None, duration: float = 10.0, loop_n: int | None = None,
               forms: tuple[str, ...] = ("array",)) -> dict:
    """The evaluator's throughput on :func:`sweep_experiment` for each plant backend and each
    ``plant.prediction_form`` in ``forms`` (the JAX plant only for forms other than array),
    with a loop of single rollouts per row set; writes ``<date>-<device>-sweep.json`` after
    every figure."""
    import jax

    from erg_jax import provenance

    backends = plant_backends(backends)
    allowed = ("array", "elementwise", "kernel")
    from erg_jax.sim import physics as physics_lib

    bad = [f for f in forms if f.partition("/")[0] not in allowed
           or f.partition("/")[2] not in ("",) + physics_lib.FORMS]
    if bad or not forms:
        raise InputError("--forms", ",".join(forms), f"must be among {list(allowed)} (plant.prediction_form), each "
                         f"optionally with '/' and one of {list(physics_lib.FORMS)} (plant.physics_form, default "
                         "array), comma-separated")
    on_accel = jax.default_backend() != "cpu"
    batches = batches or ([256, 1024, 4096, 16384] if on_accel else [16, 64])
    dtype = dtype or ("float32" if on_accel else "float64")
    loop_n = loop_n or (16 if on_accel else 4)
    dev = provenance.device_info()
    result = {
        "date": provenance.now_utc(), "device": dev, "versions": provenance.versions(), "git": provenance.git_commit(),
        "workload": "Exp 6-like: moving pose reference (plate), sampled people (head sphere + upper-arm and forearm "
                    "capsules) + one wall, 7 link capsules, 1 kHz plant, 100 Hz ERG, n_pred = 100, dt_pred = 2 ms; "
                    f"{duration:g} s rollouts; metrics included",
        "overrides_on_configs_exp6": SWEEP_OVERRIDES,
        "rows": [],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    kind = device_tag(dev)
    path = out_dir / f"{result['date'][:10]}-{kind}-sweep.json"
    runs = [(b, "array") for b in backends if "array" in forms] + [("jax", f) for f in forms if f != "array"]
    for backend, form in runs:
        done = list(result["rows"])
        prediction, _, physics = form.partition("/")
        physics = physics or "array"

        def save(rows, done=done, prediction=prediction, physics=physics):
            result["rows"] = done + [dict(r, prediction_form=prediction, physics_form=physics) for r in rows]
            files.write_json(path, result)

        try:
            with _with_overrides([f"plant.prediction_form='{prediction}'", f"plant.physics_form='{physics}'"]):
                save(sweep_workload(dtype, backend, batches, loop_n, duration, on_row=save))
        except Exception as e:  # noqa: BLE001  (e.g. out of memory at the largest batch: the rows so far are kept)
            result["rows"].append({"plant_backend": backend, "prediction_form": prediction, "physics_form": physics,
                                   "batch": None, "error": f"{type(e).__name__}: {str(e)[:2000]}"})
            print(f"{backend}/{form}: {type(e).__name__}: {str(e)[:300]}", flush=True)
            files.write_json(path, result)
    good = [r for r in result["rows"] if "error" not in r]
    best = max((r for r in good if r["batch"] > 1), key=lambda r: r["rollouts_per_s"])
    loop = [r for r in good if r["batch"] == 1 and r["plant_backend"] == best["plant_backend"]
            and r["prediction_form"] == best["prediction_form"] and r["physics_form"] == best["physics_form"]][0]
    result["best"] = {
        "plant_backend": best["plant_backend"], "prediction_form": best["prediction_form"],
        "physics_form": best["physics_form"], "batch": best["batch"],
        "rollouts_per_s": best["rollouts_per_s"],
        "predicted_steps_per_s": best["predicted_steps_per_s"],
        "speedup_over_loop": best["rollouts_per_s"] / loop["rollouts_per_s"],
        "estimated_s_for_262144_rollouts": 262144 / best["rollouts_per_s"] * (10.0 / duration),
        "target_predicted_steps_per_s": 1e9, "target_s_for_262144_rollouts": 120,  # issue 15
    }
    files.write_json(path, result)
    print(json.dumps(result["best"], indent=2))
    print(f"wrote {path}")
    return result


# --------------------------------------------------------------------------- issue 5: the single-instance controller


def controller_latency(repeats: int = 2000, dtype: str = "float64", margins_in_scan: bool = False,
                       overrides: tuple[str, ...] = (), prediction: str = "jax") -> dict:
    """``Controller.update`` with the Exp 6 constraint set (head sphere, two arm capsules;
    torque, joint, joint-speed, Cartesian-speed and energy terms; 100-step prediction)
    and ``Controller.torque``, called as a robot loop calls them: numpy in, numpy out."""
    from erg_jax import config as config_lib
    from erg_jax.deploy.controller import Controller

    root = pathlib.Path(__file__).resolve().parents[2]
    import warnings

    from erg_jax.errors import ErgJaxWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ErgJaxWarning)  # measured as given (the warning is for users, not timings)
        settings = config_lib.load(root / "configs" / "exp6.toml", list(overrides)).controller
    ctl = Controller(settings, dtype=dtype, margins_in_scan=margins_in_scan, prediction=prediction)
    q0 = np.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    q_r = q0 + np.asarray([0.3, 0.2, -0.1, 0.2, 0.0, -0.1, 0.1])
    obstacles = {"spheres": [([0.55, 0.25, 0.80], 0.10)],
                 "capsules": [([0.80, 0.20, 0.55], [0.60, 0.15, 0.40], 0.05),
                              ([0.60, 0.15, 0.40], [0.45, 0.05, 0.50], 0.05)]}
    rng = np.random.default_rng(0)
    ctl.reset(q0)
    t0 = time.perf_counter()
    ctl.update(q0, np.zeros(7), q_r, obstacles)
    ctl.torque(q0, np.zeros(7))
    compile_s = time.perf_counter() - t0
    upd, tor = [], []
    q = q0.copy()
    for i in range(repeats + 50):
        dq = 0.1 * rng.standard_normal(7)
        t = time.perf_counter()
        ctl.update(q, dq, q_r, obstacles)
        t1 = time.perf_counter()
        ticks = []
        for _ in range(10):  # the 1 kHz pattern: ten torque calls per update
            t2 = time.perf_counter()
            ctl.torque(q, dq)
            ticks.append(time.perf_counter() - t2)
        if i >= 50:
            upd.append(t1 - t)
            tor.extend(ticks)
    upd, tor = np.asarray(upd), np.asarray(tor)
    return {
        "what": "Controller.update (Exp 6 constraint set, 100-step prediction) and Controller.torque (ten per "
                "update, as at 1 kHz), numpy in/out",
        "dtype": dtype, "margins_in_scan": margins_in_scan, "prediction": prediction, "overrides": list(overrides),
        "repeats": repeats,
        "compile_s": compile_s,
        "update_median_ms": float(np.median(upd) * 1e3), "update_p99_ms": float(np.percentile(upd, 99) * 1e3),
        "update_mean_ms": float(upd.mean() * 1e3),
        "torque_median_us": float(np.median(tor) * 1e6), "torque_p99_us": float(np.percentile(tor, 99) * 1e6),
        "targets": {"update_median_ms": 0.5, "update_p99_ms": 1.0, "torque_median_us": 50.0},
    }


def mujoco_reference(repeats: int = 2000, n_steps: int = 100) -> dict:
    """MuJoCo C stepping the controller's arm (the Exp 6 robot's MuJoCo model) ``n_steps``
    times at the prediction's step (2 ms), contacts and constraints off as in the
    prediction, under constant motor torques: ``mujoco.rollout`` (the loop in C) and a
    Python loop of ``mj_step``. The yardstick of issue 15 for ``Controller.update``'s
    100-step prediction (the same arm, the same number of steps)."""
    import mujoco
    from mujoco import rollout as mj_rollout

    from erg_jax import config as config_lib
    from erg_jax.law import robot
    from erg_jax.law import settings as settings_lib

    root = pathlib.Path(__file__).resolve().parents[2]
    settings = config_lib.load(root / "configs" / "exp6.toml", []).controller
    model = robot.load_mjmodel(settings_lib.robot_config(settings.robot), timestep=0.002)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    data = mujoco.MjData(model)
    data.qpos[:] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    mujoco.mj_forward(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    ctrl = np.tile(0.5 * data.qfrc_bias[:model.nu], (1, n_steps, 1))  # half the gravity hold: the arm sags
    # skip_checks: the caller gives every array in its final shape (one rollout of n_steps)
    args = dict(initial_state=state0[None], control=ctrl, skip_checks=True, nstep=n_steps,
                state=np.empty((1, n_steps, state0.size)), sensordata=np.empty((1, n_steps, model.nsensordata)))
    c_loop, py_loop = [], []
    mj_rollout.rollout([model], [data], **args)  # first call allocates
    for _ in range(repeats):
        t = time.perf_counter()
        mj_rollout.rollout([model], [data], **args)
        c_loop.append(time.perf_counter() - t)
        mujoco.mj_setState(model, data, state0, spec)
        data.ctrl[:] = ctrl[0, 0]
        t = time.perf_counter()
        for _ in range(n_steps):
            mujoco.mj_step(model, data)
        py_loop.append(time.perf_counter() - t)
    c_loop, py_loop = np.asarray(c_loop), np.asarray(py_loop)
    # both loops did the same work: the rollout's last state is the mj_step loop's
    last = np.empty_like(state0)
    mujoco.mj_getState(model, data, last, spec)
    same = float(np.max(np.abs(args["state"][0, -1] - last)))
    moved = float(np.max(np.abs(last[1:1 + model.nq] - state0[1:1 + model.nq])))  # state: time, qpos, ...
    return {"what": f"MuJoCo C: {n_steps} steps of the Exp 6 arm at 2 ms, contacts off, constant torques "
                    "(half the gravity hold at q0)",
            "mujoco": mujoco.__version__, "steps": n_steps, "repeats": repeats,
            "rollout_median_ms": float(np.median(c_loop) * 1e3), "rollout_p99_ms": float(np.percentile(c_loop, 99) * 1e3),
            "mj_step_loop_median_ms": float(np.median(py_loop) * 1e3),
            "mj_step_loop_p99_ms": float(np.percentile(py_loop, 99) * 1e3),
            "max_abs_difference_of_the_last_states": same, "max_joint_motion_rad": moved}


def prediction_kernels(dtype: str = "float64", margins_in_scan: bool = False) -> dict:
    """What XLA launches per predicted step in ``Controller.update`` (Exp 6 set) on this
    backend: the 100-trip loop of its optimized HLO (:func:`erg_jax.app.profile.hlo_loops`)."""
    from erg_jax import config as config_lib
    from erg_jax.app.profile import hlo_loops
    from erg_jax.deploy.controller import Controller

    root = pathlib.Path(__file__).resolve().parents[2]
    ctl = Controller(config_lib.load(root / "configs" / "exp6.toml", []).controller, dtype,
                     margins_in_scan=margins_in_scan)
    q0 = np.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], ctl.np_dtype)
    obs = ctl.checked_obstacles({"spheres": [([0.55, 0.25, 0.80], 0.10)]})
    text = ctl.static_update.lower(q0, q0 * 0, q0, q0, obs).compile().as_text()
    loops = [lp for lp in hlo_loops(text) if lp["trip_count"] == ctl.structure.n_pred]
    return loops[0] if loops else {"error": "no loop of n_pred trips in the compiled update"}


def controller_main(out_dir: pathlib.Path = pathlib.Path("results/bench"), repeats: int = 2000) -> dict:
    from erg_jax import provenance

    dev = provenance.device_info()
    result = {"date": provenance.now_utc(), "device": dev, "versions": provenance.versions(),
              "git": provenance.git_commit(), "rows": [], "mujoco_reference": [], "prediction_loop": {}}
    # the two layouts of the margin computation side by side (LawStructure.margins_in_scan) and the
    # prediction through MuJoCo C (Controller(prediction="mujoco"), float64 only), interleaved, each
    # followed by MuJoCo C's 100 steps of the same arm (the yardstick, the same minute)
    for dt in ("float64", "float32"):
        for in_scan, prediction in ((False, "jax"), (True, "jax")) + (((False, "mujoco"),) if dt == "float64" else ()):
            row = controller_latency(repeats, dt, in_scan, (), prediction)
            ref = mujoco_reference(max(200, repeats // 4))
            row["update_median_over_mujoco_rollout"] = row["update_median_ms"] / ref["rollout_median_ms"]
            result["rows"].append(row)
            result["mujoco_reference"].append(ref)
            print(json.dumps(row), flush=True)
            print(json.dumps(ref), flush=True)
        result["prediction_loop"][dt] = prediction_kernels(dt)
        print(json.dumps({dt: result["prediction_loop"][dt]}), flush=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    kind = device_tag(dev)
    path = out_dir / f"{result['date'][:10]}-{kind}-controller.json"
    files.write_json(path, result)
    print(f"wrote {path}")
    return result


def certification_main(out_dir: pathlib.Path = pathlib.Path("results/bench"), repeats: int = 1000,
                       rounds: int = 2) -> dict:
    """``Controller.update`` (Exp 6 constraint set, float64) of each variant of the
    certification study (:data:`erg_jax.app.studies.CERTIFICATION_VARIANTS`), side by side:
    ``rounds`` interleaved rounds of ``repeats`` updates each, so the machine's drift
    falls on every variant alike. Writes ``<date>-<device>-certification.json``."""
    from erg_jax import provenance
    from erg_jax.app.studies import CERTIFICATION_VARIANTS

    dev = provenance.device_info()
    result = {"date": provenance.now_utc(), "device": dev, "versions": provenance.versions(),
              "git": provenance.git_commit(), "rounds": rounds, "rows": []}
    for r in range(rounds):
        for name, over in CERTIFICATION_VARIANTS.items():
            row = controller_latency(repeats, "float64", False, tuple(over))
            row.update(variant=name, round=r)
            result["rows"].append(row)
            print(json.dumps({k: row[k] for k in ("variant", "round", "update_median_ms", "update_p99_ms")}), flush=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    kind = device_tag(dev)
    path = out_dir / f"{result['date'][:10]}-{kind}-certification.json"
    files.write_json(path, result)
    print(f"wrote {path}")
    return result


# --------------------------------------------------------------------------- issue 15: the prediction alone


def prediction_main(out_dir: pathlib.Path = pathlib.Path("results/bench"), batches=None, repeats: int = 5,
                    equality_batch: int = 1024) -> dict:
    """The DSM's prediction alone (``dsm.margin`` vmapped over random arms: the 100-step scan
    and the last sample, the sweep workload's constraint set) in each ``plant.prediction_form``
    side by side: the float64 terms' largest difference from the array form on
    ``equality_batch`` arms, then predicted steps/s at each batch (float32 on an
    accelerator). What the kernel changes, without the plant and the metrics around it.
    Writes ``<date>-<device>-prediction.json`` after every figure."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from erg_jax import config as config_lib
    from erg_jax import provenance
    from erg_jax.law import dsm
    from erg_jax.law import settings as settings_lib
    from erg_jax.law.params import Obstacles

    jax.config.update("jax_enable_x64", True)  # the equality rows are float64
    on_accel = jax.default_backend() != "cpu"
    batches = batches or ([65536, 262144] if on_accel else [64, 1024])
    dtype = jnp.float32 if on_accel else jnp.float64
    root = pathlib.Path(__file__).resolve().parents[2]
    cfg = config_lib.load(root / "configs" / "exp6.toml", [o for o in SWEEP_OVERRIDES if o.startswith(("scenario.walls",
                                                                                                        "erg."))])
    forms = {"array": {}, "elementwise": {"elementwise": True}, "kernel": {"kernel": True}}
    dev = provenance.device_info()
    result = {"date": provenance.now_utc(), "device": dev, "versions": provenance.versions(), "git": provenance.git_commit(),
              "workload": "dsm.margin vmapped over random arms (q ~ q0 + N(0, 0.2), q̇ ~ N(0, 0.5), q_v ~ q0 + N(0, 0.3)): "
                          "the 100-step prediction with every margin in the scan and the last sample; Exp 6's constraint "
                          "set with one wall, the head sphere, two arm capsules, link capsules",
              "equality": [], "rows": []}
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{result['date'][:10]}-{device_tag(dev)}-prediction.json"

    def setup(dt, b):
        params, structure = settings_lib.law(cfg.controller, dt)
        f = lambda x: jnp.asarray(x, dt)  # noqa: E731
        obs = Obstacles(wall_normal=f([[-1.0, 0.0, 0.0]]), wall_offset=f([0.4]), sphere_center=f([[0.55, 0.25, 0.80]]),
                        sphere_radius=f([0.10]), capsule_start=f([[0.80, 0.20, 0.55], [0.60, 0.15, 0.40]]),
                        capsule_end=f([[0.60, 0.15, 0.40], [0.45, 0.05, 0.50]]), capsule_radius=f([0.05, 0.05]))
        rng = np.random.default_rng(0)
        q0 = np.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
        states = [f(q0 + 0.2 * rng.standard_normal((b, 7))), f(0.5 * rng.standard_normal((b, 7))),
                  f(q0 + 0.3 * rng.standard_normal((b, 7)))]
        return params, structure, obs, states

    def compiled(params, structure, obs, kw):
        s = dataclasses.replace(structure, **kw)
        return jax.jit(jax.vmap(lambda q, qd, qv: dsm.margin(params, s, q, qd, qv, obs).terms))

    def record(key, row):
        result[key].append(row)
        print(json.dumps(row)[:400], flush=True)
        files.write_json(path, result)

    params, structure, obs, states = setup(jnp.float64, equality_batch)
    terms = {}
    for name, kw in forms.items():
        try:
            t0 = time.perf_counter()
            terms[name] = np.asarray(compiled(params, structure, obs, kw)(*states))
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
        for name, kw in forms.items():
            try:
                t0 = time.perf_counter()
                t32 = np.asarray(compiled(params32, structure32, obs32, kw)(*states32), np.float64)
                rel = np.abs(t32 - terms["array"]) / scale
                row = {"form": name, "batch": equality_batch, "dtype": "float32", "against": "array, float64",
                       "compile_plus_run_s": time.perf_counter() - t0, "max_rel_diff": float(np.max(rel)),
                       "p99_rel_diff": float(np.quantile(rel, 0.99)), "relative_to": "max(|term|, 1)"}
            except Exception as e:  # noqa: BLE001
                row = {"form": name, "dtype": "float32", "error": f"{type(e).__name__}: {str(e)[:2000]}"}
            record("equality", row)
    for b in batches:
        params, structure, obs, states = setup(dtype, b)
        for name, kw in forms.items():
            try:
                fn = compiled(params, structure, obs, kw)
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*states))
                first = time.perf_counter() - t0
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(*states))
                    times.append(time.perf_counter() - t0)
                med = float(np.median(times))
                row = {"form": name, "batch": b, "dtype": jnp.dtype(dtype).name, "compile_plus_first_s": first,
                       "median_s": med, "repeats": repeats, "predicted_steps_per_s": b * structure.n_pred / med}
            except Exception as e:  # noqa: BLE001  (e.g. out of memory at the largest batch)
                row = {"form": name, "batch": b, "error": f"{type(e).__name__}: {str(e)[:2000]}"}
            record("rows", row)
    print(f"wrote {path}")
    return result


# --------------------------------------------------------------------------- issue 15: layouts side by side

#: the compiled layouts measured against each other: name → (what it is, a context manager
#: that traces with it). "lu" is the layout before the fused solve; add a row per change.
def _layouts():
    from erg_jax.law import dynamics

    return {
        "lu": ("jnp.linalg.solve (LU with pivoting: library calls) for the 7x7 solves of the prediction, the "
               "JAX plant and the contact's effective mass", lambda: dynamics.use_solver("lu")),
        "cholesky": ("dynamics.spd_solve: an unrolled Cholesky solve in element-wise operations",
                     lambda: dynamics.use_solver("cholesky")),
        "elementwise": ("plant.prediction_form = 'elementwise': each predicted step in scalar form, one arm per "
                        "lane (erg_jax.law.fused); the evaluator only (the controller is unchanged)",
                        lambda: _with_overrides(["plant.prediction_form='elementwise'"])),
        "kernel": ("plant.prediction_form = 'kernel': the element-wise prediction scan as one Pallas kernel, a "
                   "block of arms per program (erg_jax.law.kernel; Triton on a GPU, interpret mode elsewhere); "
                   "the evaluator only", lambda: _with_overrides(["plant.prediction_form='kernel'"])),
        "physics": ("plant.physics_form = 'elementwise': each 1 kHz plant step and what it judges in scalar form "
                    "(erg_jax.sim.physics; the JAX plant); the prediction in the array form",
                    lambda: _with_overrides(["plant.physics_form='elementwise'"])),
        "kernel/elementwise": ("the prediction as the Pallas kernel, the plant step element-wise",
                               lambda: _with_overrides(["plant.prediction_form='kernel'",
                                                        "plant.physics_form='elementwise'"])),
        "kernel/kernel": ("the prediction as the Pallas kernel, each plant step as another (one launch per step)",
                          lambda: _with_overrides(["plant.prediction_form='kernel'", "plant.physics_form='kernel'"])),
    }


#: the layouts that change ``Controller.update`` (the others change only the evaluator)
_CONTROLLER_LAYOUTS = ("lu", "cholesky")
#: the layouts with a Pallas kernel: left out of the default on a CPU (interpret mode)
_INTERPRETED_LAYOUTS = ("kernel", "kernel/elementwise", "kernel/kernel")


def chosen_layouts(names, on_accel: bool) -> tuple[dict, list]:
    """(name → layout, names left out) for ``--layouts``: the names given (checked), or by
    default all, except on a CPU the Pallas kernels' (interpret mode: minutes to compile,
    no figure of a kernel's speed)."""
    layouts = _layouts()
    if names:
        bad = [n for n in names if n not in layouts]
        if bad:
            raise InputError("--layouts", ",".join(bad), f"must be among {list(layouts)}")
        return {n: layouts[n] for n in names}, []
    if on_accel:
        return layouts, []
    left_out = [n for n in layouts if n in _INTERPRETED_LAYOUTS]
    return {n: v for n, v in layouts.items() if n not in left_out}, left_out


def _rollout_difference(layouts, duration: float) -> dict:
    """One Exp 6-like float64 rollout (one sampled person) traced under each layout: the largest
    differences of q, q_v, τ, Δ and the contact's effective mass from the first layout's."""
    import dataclasses

    import jax

    from erg_jax import config
    from erg_jax.sim import rollout as simulate

    recs, out = {}, {}
    for name, (_, ctx) in layouts.items():
        try:
            with ctx():
                base = sweep_experiment("float64", "jax", duration)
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


def layout_main(out_dir: pathlib.Path = pathlib.Path("results/bench"), batches=None, repeats: int = 1000,
                rounds: int = 2, duration: float = 1.0, names=None) -> dict:
    """The compiled layouts of :func:`_layouts` side by side in one run: their float64
    rollouts' differences, ``Controller.update`` latency (CPU-style single instance,
    ``rounds`` interleaved rounds) and the evaluator's throughput on the sweep workload
    (float32 on an accelerator) at each batch. Writes ``<date>-<device>-layout.json``
    after every figure."""
    import jax

    from erg_jax import provenance

    on_accel = jax.default_backend() != "cpu"
    layouts, left_out = chosen_layouts(names, on_accel)
    if left_out:
        print(f"layouts {', '.join(left_out)} left out on a CPU (Pallas interpret mode); name them with --layouts",
              flush=True)
    batches = batches or ([1024, 16384, 65536] if on_accel else [16])
    dtype = "float32" if on_accel else "float64"
    dev = provenance.device_info()
    result = {"date": provenance.now_utc(), "device": dev, "versions": provenance.versions(),
              "git": provenance.git_commit(), "layouts": {n: w for n, (w, _) in layouts.items()},
              "left_out": {n: "a Pallas kernel: interpret mode on a CPU (--layouts names it)" for n in left_out},
              "equality": None, "controller": [], "sweep": []}
    out_dir.mkdir(parents=True, exist_ok=True)
    kind = device_tag(dev)
    path = out_dir / f"{result['date'][:10]}-{kind}-layout.json"
    result["equality"] = _rollout_difference(layouts, duration)
    print(json.dumps(result["equality"]), flush=True)
    files.write_json(path, result)
    if on_accel:  # the single-instance controller's latency is a CPU figure (issue 15 item 6)
        rounds, result["controller"] = 0, "not measured on an accelerator"
    for r in range(rounds):
        for name, (_, ctx) in layouts.items():
            if name not in _CONTROLLER_LAYOUTS:
                continue
            with ctx():
                row = controller_latency(repeats, "float64", False)
            row.update(layout=name, round=r)
            result["controller"].append(row)
            print(json.dumps({k: row[k] for k in ("layout", "round", "compile_s", "update_median_ms",
                                                  "update_p99_ms")}), flush=True)
            files.write_json(path, result)
    for name, (_, ctx) in layouts.items():
        done = list(result["sweep"])

        def save(rows, done=done, name=name):
            result["sweep"] = done + [dict(r, layout=name) for r in rows]
            files.write_json(path, result)

        if "error" in result["equality"]["layouts"].get(name, {}):
            continue  # it could not be built: its error is in "equality"
        try:
            with ctx():
                save(sweep_workload(dtype, "jax", batches, 1, duration, on_row=save))
        except Exception as e:  # noqa: BLE001  (e.g. out of memory at the largest batch: the rows so far are kept)
            result["sweep"].append({"layout": name, "error": f"{type(e).__name__}: {str(e)[:2000]}"})
            print(f"layout {name}: {type(e).__name__}: {str(e)[:300]}", flush=True)
            files.write_json(path, result)
    files.write_json(path, result)
    print(f"wrote {path}")
    return result
