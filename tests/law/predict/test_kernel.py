"""The prediction scan as one Pallas kernel (erg_jax.law.predict.kernel) as a GPU runs it, in
float32, against the float64 array form of the law, in Pallas' interpret mode on this CPU. The
kernel in float64 against the array form, in nested vmaps: tests/law/predict/test_forms.py; the
evaluator's workload with the kernel: tests/sim/step/test_physics.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax import config
from erg_jax.law import dsm
from erg_jax.law import settings as settings_lib
from erg_jax.law.params import Obstacles
from paths import REPO as ROOT


def _terms(params, structure, obstacles, velocities):
    return lambda q, qd, q_v: dsm.margin(params, structure, q, qd, q_v, obstacles, velocities).terms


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
    for dtype, form in ((jnp.float64, "array"), (jnp.float32, "kernel")):
        params, structure = settings_lib.law(cfg.controller, dtype)
        f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        obstacles = Obstacles(wall_normal=f([[-1.0, 0.0, 0.0]]), wall_offset=f([0.4]),
                              sphere_center=f([[0.55, 0.25, 0.80]]), sphere_radius=f([0.10]),
                              capsule_start=f([[0.80, 0.20, 0.55], [0.3, -0.4, 0.5]]),
                              capsule_end=f([[0.60, 0.15, 0.40], [0.35, -0.2, 0.45]]), capsule_radius=f([0.05, 0.04]))
        velocities = jax.tree.map(lambda x: 0.3 * jnp.ones_like(x), obstacles)
        s = dataclasses.replace(structure, prediction_form=form)
        fn = jax.jit(jax.vmap(_terms(params, s, obstacles, velocities)))
        out[form] = np.asarray(fn(*(f(x) for x in states)), np.float64)
    assert np.isfinite(out["array"]).all()
    np.testing.assert_allclose(out["kernel"], out["array"], rtol=1e-3, atol=1e-6, err_msg="float32 kernel vs float64")
