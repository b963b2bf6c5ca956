"""The prediction scan as one Pallas kernel (erg_jax.law.predict.kernel), in Pallas' interpret mode
on this CPU, against the array form of the law (float64): Δ's terms with every constraint
class, moving obstacles and the sample margin, in nested vmaps over a batch that fills several
programs and a padded last one, against a loop of single array-form calls; and the
float32 kernel (a GPU's) against the float64 law. The evaluator's workload with the kernel:
tests/sim/step/test_physics.py (one array-form reference for every form)."""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.errors import InputError
from erg_jax.law import dsm
from erg_jax.law.predict import kernel
from erg_jax.law import settings as settings_lib
from erg_jax.law.params import Obstacles
from paths import REPO as ROOT



@pytest.fixture(scope="module")
def law():
    jax.config.update("jax_enable_x64", True)
    cfg = config.load(ROOT / "configs" / "exp6.toml", [
        "erg.sample_margin=true", "erg.obstacle_motion='velocity'",
        "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']",
        "erg.link_radii=[0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112]"])
    params, structure = settings_lib.law(cfg.controller, jnp.float64)
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    obstacles = Obstacles(wall_normal=f([[-1.0, 0.0, 0.0]]), wall_offset=f([0.4]),
                          sphere_center=f([[0.55, 0.25, 0.80]]), sphere_radius=f([0.10]),
                          capsule_start=f([[0.80, 0.20, 0.55], [0.3, -0.4, 0.5]]),
                          capsule_end=f([[0.60, 0.15, 0.40], [0.35, -0.2, 0.45]]), capsule_radius=f([0.05, 0.04]))
    velocities = jax.tree.map(lambda x: 0.3 * jnp.ones_like(x), obstacles)
    return params, structure, obstacles, velocities


def _terms(params, structure, obstacles, velocities):
    return lambda q, qd, q_v: dsm.margin(params, structure, q, qd, q_v, obstacles, velocities).terms


def test_nested_vmaps_equal_a_loop_of_single_calls(law):
    """3 x 5 arms (the pairs axis and an inner one, e.g. the step check's fractions) with
    4 arms per program: 4 programs, the last padded; q_v shared by the inner axis only. Each
    arm against the array form's Δ terms of it alone (every class active, so each is compared).
    One kernel program, not also the unbatched one (12 s of compile here): an unbatched call is
    the same ``_call`` on a batch of one (block 1, nothing padded), and the evaluator's workload
    runs the kernel vmapped too (tests/sim/step/test_physics.py)."""
    params, structure, obstacles, velocities = law
    one = _terms(params, dataclasses.replace(structure, kernel=True), obstacles, velocities)
    array_fn = jax.jit(_terms(params, structure, obstacles, velocities))
    rng = np.random.default_rng(4)
    q0 = jnp.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    qs = q0[None, None] + 0.2 * jnp.asarray(rng.standard_normal((3, 5, 7)))
    qds = jnp.asarray(0.5 * rng.standard_normal((3, 5, 7)))
    q_vs = q0[None] + 0.3 * jnp.asarray(rng.standard_normal((3, 7)))
    assert "pallas_call" in str(jax.make_jaxpr(one)(qs[0, 0], qds[0, 0], q_vs[0])), "the kernel must be what runs"
    with kernel.use_block(4):
        batched = jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, 0, None)), in_axes=(0, 0, 0)))
        ours = np.asarray(batched(qs, qds, q_vs))
    for i in range(3):
        for j in range(5):
            want = np.asarray(array_fn(qs[i, j], qds[i, j], q_vs[i]))
            assert np.isfinite(want).all() and (want[:7] != 0).all(), (i, j)
            np.testing.assert_allclose(ours[i, j], want, rtol=0, atol=1e-9, err_msg=f"kernel vs array form [{i}, {j}]")


def test_block_must_be_a_power_of_two():
    with pytest.raises(InputError, match=r"^block = 12: must be a power of two$"):
        with kernel.use_block(12):
            pass


def test_float32_kernel_stays_near_the_float64_law():
    """The kernel as a GPU runs it (float32) against the float64 array form on 16 random arms:
    every Δ term within 1e-3 relative (measured: ≤ 1.6e-4, the capsule term's)."""
    cfg = config.load(ROOT / "configs" / "exp6.toml", [
        "erg.sample_margin=true", "erg.obstacle_motion='velocity'",
        "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']",
        "erg.link_radii=[0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112]"])
    rng = np.random.default_rng(4)
    q0 = np.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    states = (q0 + 0.2 * rng.standard_normal((16, 7)), 0.5 * rng.standard_normal((16, 7)),
              q0 + 0.3 * rng.standard_normal((16, 7)))
    out = {}
    for dtype, use_kernel in ((jnp.float64, False), (jnp.float32, True)):
        params, structure = settings_lib.law(cfg.controller, dtype)
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        obstacles = Obstacles(wall_normal=f([[-1.0, 0.0, 0.0]]), wall_offset=f([0.4]),
                              sphere_center=f([[0.55, 0.25, 0.80]]), sphere_radius=f([0.10]),
                              capsule_start=f([[0.80, 0.20, 0.55], [0.3, -0.4, 0.5]]),
                              capsule_end=f([[0.60, 0.15, 0.40], [0.35, -0.2, 0.45]]), capsule_radius=f([0.05, 0.04]))
        velocities = jax.tree.map(lambda x: 0.3 * jnp.ones_like(x), obstacles)
        s = dataclasses.replace(structure, kernel=use_kernel)
        fn = jax.jit(jax.vmap(_terms(params, s, obstacles, velocities)))
        out[use_kernel] = np.asarray(fn(*(f(x) for x in states)), np.float64)
    assert np.isfinite(out[False]).all()
    np.testing.assert_allclose(out[True], out[False], rtol=1e-3, atol=1e-6, err_msg="float32 kernel vs float64")
