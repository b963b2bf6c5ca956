"""Why does the Pallas prediction kernel compile so slowly on a GPU? One variant per process.

python kdiag.py VARIANT BLOCK  -> one JSON line: lower_s, compile_s, first_run_s, run_s
"""
import dataclasses, json, os, pathlib, sys, time
import jax, jax.numpy as jnp, numpy as np
from erg_jax import config as config_lib
from erg_jax.law import dsm, fused, kernel, settings as settings_lib
from erg_jax.law.params import Obstacles

variant, block = sys.argv[1], int(sys.argv[2])
kernel.RELOAD = os.environ.get("RELOAD", "1") == "1"
batch = int(sys.argv[3]) if len(sys.argv) > 3 else 1024
dtype = jnp.float32
cfg = config_lib.load(pathlib.Path("configs/exp6.toml"))
params, structure = settings_lib.law(cfg.controller, dtype)
structure = dataclasses.replace(structure, kernel=True)
f = lambda x: jnp.asarray(x, dtype)
obs = Obstacles(wall_normal=f([[-1.0, 0.0, 0.0]]), wall_offset=f([0.4]), sphere_center=f([[0.55, 0.25, 0.80]]),
                sphere_radius=f([0.10]), capsule_start=f([[0.80, 0.20, 0.55], [0.60, 0.15, 0.40]]),
                capsule_end=f([[0.60, 0.15, 0.40], [0.45, 0.05, 0.50]]), capsule_radius=f([0.05, 0.05]))
rng = np.random.default_rng(0)
q0 = np.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
states = [f(q0 + 0.2 * rng.standard_normal((batch, 7))), f(0.5 * rng.standard_normal((batch, 7))),
          f(q0 + 0.3 * rng.standard_normal((batch, 7)))]


def step_body(static, read, blk, dt):
    """the dynamics step alone in the fori_loop (no margins)"""
    first = {**read[0](), **read[1]()}
    q0, qd0 = [first["q"][i] for i in range(7)], [first["qd"][i] for i in range(7)]

    def body(j, carry):
        q_h, qd_h = carry
        a = {**read[0](), **read[1]()}
        params = kernel._as_params(a["params"])
        _, qdd, _, _ = fused.step_lists(params, q_h, qd_h, a["q_v"])
        qd_n = [qd_h[i] + params.dt_pred * qdd[i] for i in range(7)]
        return [q_h[i] + params.dt_pred * qd_n[i] for i in range(7)], qd_n

    q_e, qd_e = jax.lax.fori_loop(0, static, body, (q0, qd0))
    return q_e + qd_e


if variant == "step":
    def one(q, qd, qv):
        inputs = kernel._inputs(params, structure, q, qd, qv, obs, None)
        inv = {"params": inputs.pop("params")}
        return kernel.lanes(step_body, 100, 14, "diag_step", inv, {"q": q, "qd": qd, "q_v": qv}, dtype)
else:  # the full prediction (dsm.margin, kernel form)
    def one(q, qd, qv):
        return dsm.margin(params, structure, q, qd, qv, obs).terms

row = {"variant": variant, "block": block, "reload": kernel.RELOAD, "batch": batch, "jax": jax.__version__,
       "xla_flags": os.environ.get("XLA_FLAGS", "")}
with kernel.use_block(block):
    fn = jax.jit(jax.vmap(one))
    t0 = time.perf_counter(); low = fn.lower(*states); row["lower_s"] = time.perf_counter() - t0
    print(json.dumps(row), flush=True)
    t0 = time.perf_counter(); comp = low.compile(); row["compile_s"] = time.perf_counter() - t0
    print(json.dumps(row), flush=True)
    t0 = time.perf_counter(); jax.block_until_ready(comp(*states)); row["first_run_s"] = time.perf_counter() - t0
    ts = []
    for _ in range(5):
        t0 = time.perf_counter(); jax.block_until_ready(comp(*states)); ts.append(time.perf_counter() - t0)
    row["run_s"] = float(np.median(ts)); row["steps_per_s"] = batch * 100 / row["run_s"]
print(json.dumps(row), flush=True)
