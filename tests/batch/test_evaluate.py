"""The batch evaluator against a loop of single rollouts, and sharded against unsharded."""

import functools
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.batch import evaluate
from erg_jax.sim import metrics, rollout as simulate
from erg_jax.errors import ErgJaxError

from problems import EXP5_TINY
from paths import REPO as ROOT

OVERRIDES = EXP5_TINY


@functools.lru_cache(maxsize=None)
def _setup():
    """One experiment for the file (its chunk functions are cached on it: a test that runs a
    chunk size another ran reuses the compiled program), its people, keys and two settings."""
    ex = config.build(config.load(ROOT / "configs" / "exp5.toml", OVERRIDES), backend="jax")
    keys = jax.random.split(jax.random.key(11), 3)
    ex, tracks = config.with_people(ex, keys)
    params = evaluate.stack_params(ex.params, {"kappa_s": [150.0, 40.0], "zeta_s": [0.4, 0.25]})
    return ex, params, tracks, keys


def test_evaluate_equals_a_loop_of_single_rollouts():
    ex, params, tracks, keys = _setup()
    chunks = []
    got = evaluate.evaluate(ex, params, tracks, keys, chunk=4, on_chunk=lambda i, m, s: chunks.append(i))
    assert chunks == [0, 1], "6 pairs in chunks of 4: the last one padded"
    single = jax.jit(simulate.rollout, static_argnums=3)
    for p in range(2):
        for s in range(3):  # indexed in numpy: eagerly, each jnp index is a small program to compile
            pp = jax.tree.map(lambda x: np.asarray(x)[p], params)
            sc = ex.world.__class__(**{**vars(ex.world), "obstacles": jax.tree.map(lambda x: np.asarray(x)[s], tracks)})
            rec = single(pp, sc, keys[s], ex.shape)
            want = metrics.as_running(metrics.summarize(rec, jnp.asarray(ex.ref_start), 0.05, ex.t_erg, ex.body_mass,
                                                        ex.energy_limit, 0.02))
            assert sorted(want) == sorted(got)
            for name, w in want.items():
                np.testing.assert_allclose(got[name][p, s], np.asarray(w), rtol=1e-9, atol=1e-12, err_msg=name)
    assert got["min_distance"].shape == (2, 3)
    assert got["contact_count"].dtype.kind == "i" and got["nonfinite"].dtype == bool, "all computed: own dtypes"
    assert np.ptp(got["min_distance"]) > 1e-3, "the sampled motions must differ"

    # a tuner calls evaluate many times on one experiment: nothing is compiled again
    compiles = []

    def listen(event, seconds, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        again = evaluate.evaluate(ex, params, tracks, keys, chunk=4)
        part = evaluate.evaluate(ex, params, tracks, keys, chunk=4, chunks=[0])
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiles == [], f"{len(compiles)} compilation(s) on a repeated call"
    np.testing.assert_array_equal(again["min_distance"], got["min_distance"])

    # chunk 0 holds pairs 0..3 = (p 0, s 0..2), (p 1, s 0); the rest is NaN in every metric, ints and flags too
    for name, v in part.items():
        assert v.dtype == np.float64, name
        flat = v.reshape((6,) + v.shape[2:])
        assert np.isnan(flat[4:]).all(), name
        np.testing.assert_array_equal(flat[:4], got[name].reshape(flat.shape)[:4].astype(np.float64), err_msg=name)
    with pytest.raises(ErgJaxError, match="chunks: 2 is not a chunk index; allowed: 0..1"):
        evaluate.evaluate(ex, params, tracks, keys, chunk=4, chunks=[2])


def test_plan_refuses_a_rollout_that_cannot_fit():
    ex, params, tracks, keys = _setup()
    with pytest.raises(evaluate.ChunkTooLarge, match="one rollout alone needs .* more than the memory budget of 0.000954 MiB"):
        evaluate.plan(ex, 2, 3, tracks, budget=1000)
    # fewer pairs than the chunk asked for: the power of two at or above them (one program for
    # runs of 5 to 8 pairs), never above the chunk asked for
    sizes = {(p, s, c): evaluate.plan(ex, p, s, tracks, chunk=c).chunk
             for p, s, c in ((2, 3, 100), (2, 3, None), (1, 5, None), (2, 4, None), (3, 3, None), (3, 3, 12), (3, 3, 4))}
    assert sizes == {(2, 3, 100): 8, (2, 3, None): 8, (1, 5, None): 8, (2, 4, None): 8, (3, 3, None): 16,
                     (3, 3, 12): 12, (3, 3, 4): 4}
    assert evaluate.plan(ex, 2, 3, tracks, chunk=100).n_chunks == 1
    with pytest.raises(ErgJaxError, match="chunk = 0"):
        evaluate.plan(ex, 2, 3, tracks, chunk=0)


def test_plan_rounds_small_runs_up_to_the_floor_asked_for(monkeypatch):
    ex, params, tracks, keys = _setup()
    monkeypatch.setenv("ERG_JAX_MIN_CHUNK", "32")
    sizes = {(p, s, c): evaluate.plan(ex, p, s, tracks, chunk=c, measure=False).chunk
             for p, s, c in ((2, 3, 100), (2, 3, None), (5, 10, None), (3, 3, 12))}
    # the floor, never above the chunk asked for; a run over the floor as before
    assert sizes == {(2, 3, 100): 32, (2, 3, None): 32, (5, 10, None): 64, (3, 3, 12): 12}
    assert evaluate.plan(ex, 2, 3, tracks, chunk=100, measure=False).record()["min_chunk"] == 32
    for bad in ("0", "many"):
        monkeypatch.setenv("ERG_JAX_MIN_CHUNK", bad)
        with pytest.raises(ErgJaxError, match=f"ERG_JAX_MIN_CHUNK = '{bad}': must be a positive number"):
            evaluate.plan(ex, 2, 3, tracks, measure=False)


SHARDED = """
import os, sys, pathlib, numpy as np, jax
jax.config.update("jax_enable_x64", True)
sys.path[:0] = [{here!r}, {tests!r}]
import test_evaluate as T
from erg_jax.batch import evaluate
assert len(jax.devices()) == 4, jax.devices()
ex, params, tracks, keys = T._setup()
four = evaluate.evaluate(ex, params, tracks, keys, chunk=4, devices=jax.devices())
np.savez({out!r}, **four)
print("ok", evaluate.plan(ex, 2, 3, tracks, chunk=4, devices=jax.devices()).chunk)
"""


def test_plan_measures_the_compiled_chunk_where_the_guess_binds():
    ex, params, tracks, keys = _setup()
    per, shared = evaluate.rollout_bytes(ex, tracks), evaluate.shared_bytes(tracks)
    assert shared == sum(np.asarray(x).nbytes for x in jax.tree.leaves(tracks)), "the S tracks, once"
    assert per < evaluate.record_bytes(ex, tracks) / 2, "running metrics: no record is held"
    assert evaluate.plan(ex, 2, 3, tracks).rule == "guess", "a small run under the default budget compiles nothing"
    budget = shared + int(7.5 * per)  # the guess (3 x per pair) fits 2 of the 6 pairs beside the tracks
    guess = evaluate.plan(ex, 2, 3, tracks, budget=budget, measure=False)
    assert (guess.chunk, guess.rule, guess.measured_bytes_per_pair) == (2, "guess", None)
    assert (guess.shared_bytes, guess.form) == (shared, "running")
    pl = evaluate.plan(ex, 2, 3, tracks, budget=budget)
    assert pl.rule == "measured" and pl.measured_bytes_per_pair > 0
    assert pl.chunk == min(8, (budget - shared) // pl.measured_bytes_per_pair) and pl.chunk > guess.chunk
    assert pl.n_chunks == -(-6 // pl.chunk)
    # XLA's own account of the chunk chosen (compiled at that size, not the probe's): it fits the budget
    fn = evaluate.make_chunk_fn(ex, tracks, (), 0.05, 0.02, tuple(jax.local_devices()[:1]))
    idx = jnp.zeros(pl.chunk, jnp.int32)
    stats = fn.lower(params, tracks, keys, {}, None, idx, idx).compile().memory_analysis()
    used = stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes - stats.alias_size_in_bytes
    assert shared + per * pl.chunk <= used <= budget
    # an extra reduction reads the record: its chunk is planned by the record
    whole = evaluate.record_bytes(ex, tracks)
    rec = evaluate.plan(ex, 2, 3, tracks, budget=shared + int(7.5 * whole), measure=False, record=True)
    assert (rec.bytes_per_rollout, rec.form, rec.chunk) == (whole, "record", 2)


@pytest.mark.subprocess
def test_sharded_over_four_cpu_devices_equals_unsharded(tmp_path):
    out = tmp_path / "four.npz"
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
    code = SHARDED.format(here=os.path.dirname(os.path.abspath(__file__)), tests=str(ROOT / "tests"), out=str(out))
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1] == "ok 4"
    ex, params, tracks, keys = _setup()
    here = evaluate.evaluate(ex, params, tracks, keys, chunk=4)
    four = np.load(out)
    assert sorted(four.files) == sorted(here)
    for k in here:  # the same program on one device, in this process: the same bits
        np.testing.assert_array_equal(four[k], here[k], err_msg=k)


def _mismatch_spec(**ranges):
    from erg_jax.fields import Checker
    from erg_jax.sim import mismatch

    return mismatch.MISMATCH.validate({"seed": 5, **ranges}, Checker("<test>"))


def test_evaluate_with_mismatch_equals_a_loop_of_single_rollouts_with_applied_worlds():
    """Each scenario's world gets its own drawn model error inside the batch, exactly as
    ``mismatch.apply`` on that scenario alone."""
    from erg_jax.law import settings
    from erg_jax.sim import mismatch

    ex, params, tracks, keys = _setup()
    spec = _mismatch_spec(payload_mass={"min": 0.0, "max": 8.0}, payload_com_z={"min": 0.0, "max": 0.1},
                          friction_scale={"min": 0.5, "max": 2.0}, damping={"min": 0.0, "max": 2.0},
                          armature={"min": 0.0, "max": 0.2}, sensing_delay={"min": 0.0, "max": 0.03},
                          sensing_noise={"min": 0.0, "max": 0.01}, control_latency={"min": 0, "max": 1})
    values = mismatch.draw(spec, 3, 11, ex.t_erg)
    got = evaluate.evaluate(ex, params, tracks, keys, mismatch=values, chunk=4)
    robot_cfg = settings.robot_config(ex.config.plant["robot"])
    single = jax.jit(simulate.rollout, static_argnums=3)
    apply = jax.jit(lambda world, v: mismatch.apply(world, v, robot_cfg, t_erg=ex.t_erg))  # one program, not ~100

    def summary(pp, world, key):
        rec = single(pp, world, key, ex.shape)
        return metrics.as_running(metrics.summarize(rec, jnp.asarray(ex.ref_start), 0.05, ex.t_erg, ex.body_mass,
                                                    ex.energy_limit, 0.02))

    changed = []
    for s in range(3):
        plain = ex.world.__class__(**{**vars(ex.world), "obstacles": jax.tree.map(lambda x: np.asarray(x)[s], tracks)})
        world = apply(plain, {k: jnp.asarray(v[s]) for k, v in values.items()})
        for p in range(2):
            pp = jax.tree.map(lambda x: np.asarray(x)[p], params)
            want = summary(pp, world, keys[s])
            for name, w in want.items():
                np.testing.assert_allclose(got[name][p, s], np.asarray(w), rtol=1e-9, atol=1e-12,
                                           err_msg=f"{name} (p {p}, s {s})")
        exact = summary(jax.tree.map(lambda x: np.asarray(x)[0], params), plain, keys[s])
        changed.append(abs(float(exact["tracking_error_integral"]) - got["tracking_error_integral"][0, s]))
    assert max(changed) > 1e-4, f"the drawn model error must change the rollouts: {changed}"

    with pytest.raises(ErgJaxError, match=r"mismatch: every drawn field needs one value per scenario \(3\)"):
        evaluate.evaluate(ex, params, tracks, keys, mismatch={"damping": np.zeros(2)})
    with pytest.raises(ErgJaxError, match="mismatch: 'mass' is not a mismatch field; allowed: "):
        evaluate.evaluate(ex, params, tracks, keys, mismatch={"mass": np.zeros(3)})
