"""The profiler's HLO reading (``erg_jax.app.bench.hlo.hlo_loops``) on a compiled loop whose
trip count and body are known: a scan of 13 steps with a six-element carry (XLA prints
``/*index=5*/`` inside such a tuple type) and a 7×7 solve in its body."""

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.app.bench.hlo import hlo_loops


def test_hlo_loops_finds_the_scan_with_its_trip_count_and_body():
    a = jnp.asarray(np.eye(7) * 3.0 + 0.1)

    def f(x):
        def body(c, _):
            u, v, w, y, z, k = c
            u = jnp.linalg.solve(a + jnp.diag(v * v), u + jnp.sin(v))  # a matrix of the carry: not hoisted
            return (u, v * 1.01, w + u.sum(), y * 0.99 + u, z + jnp.cos(y), k + 1), None

        c, _ = jax.lax.scan(body, (x, x, 0.0, x, x, 0), None, length=13)
        return c[0] + c[1] + c[2] + c[3] + c[4] + c[5]

    text = jax.jit(f).lower(jnp.ones(7)).compile().as_text()
    assert "/*index=5*/" in text, "the case the parser once missed"
    loops = [lp for lp in hlo_loops(text) if lp["trip_count"] == 13]
    assert len(loops) == 1, hlo_loops(text)
    (lp,) = loops
    assert lp["fusions"] >= 1 and lp["kernels_per_iteration"] >= lp["fusions"]
    if jax.default_backend() == "cpu":  # jnp.linalg.solve is LAPACK's LU + triangular solves there
        assert any("getrf" in k for k in lp["library_calls"]), lp
    assert hlo_loops("ENTRY %main () -> f32[] {\n  ROOT %c = f32[] constant(1)\n}\n") == []


def test_the_mujoco_yardstick_steps_the_arm_in_both_loops_alike():
    """bench_controller.mujoco_reference times ``mujoco.rollout`` and a loop of ``mj_step`` on the
    same work: their last states agree exactly and the arm moved (the steps did something)."""
    from erg_jax.app.bench import controller as bench_controller

    ref = bench_controller.mujoco_reference(repeats=2, n_steps=20)
    assert ref["max_abs_difference_of_the_last_states"] == 0.0
    assert ref["max_joint_motion_rad"] > 1e-4
    assert ref["rollout_median_ms"] > 0 and ref["mj_step_loop_median_ms"] > 0


def test_benchmark_files_name_the_card_and_the_number_of_cards():
    from erg_jax.provenance import device_tag

    assert device_tag({"backend": "gpu", "device_kind": "NVIDIA H100 80GB HBM3", "device_count": 1}) \
        == "nvidia-h100-80gb-hbm3"
    assert device_tag({"backend": "gpu", "device_kind": "NVIDIA H200", "device_count": 4}) == "nvidia-h200x4"
    assert device_tag({"backend": "cpu", "device_kind": "cpu", "device_count": 4}) == "cpu"
