"""float32 (the GPU path) against float64 (the reference) for one rollout and for the batch evaluator.

Tolerances: float32 rounds every operation to ε = 2⁻²³ ≈ 1.2e-7 of the value's scale.
The closed loop is stable (PD+g pulls the arm back), so the rounding errors of its N
plant steps add up like a random walk, √N·ε of each field's scale, not exponentially.
The metrics (functions of q and of distances) stay within that; the record's τ, q̇, Δ
and energy, into which the gains and the DSM's κ-scaling amplify q's error, get a
factor 10 (measured: q̇ 8x below that bound, q 100x).
"""

import dataclasses
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax import config
from erg_jax.batch import evaluate
from erg_jax.sim import human, rollout as simulate
from paths import REPO

CONFIGS = REPO / "configs"
EPS32 = float(np.finfo(np.float32).eps)
STEP = "scenario.references=[{time=0.5,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]"


def _build(name, overrides, dtype):
    return config.build(config.load(CONFIGS / f"{name}.toml", [*overrides, f"plant.dtype='{dtype}'"]), backend="jax")


def test_float32_rollout_follows_the_float64_one():
    """Exp 1's first step, 2 s (N = 2000 plant steps): every field within 10·√N·ε of its scale."""
    recs, n_steps = {}, None
    for dtype in ("float64", "float32"):
        ex = _build("exp1", ["scenario.duration=2.0", STEP], dtype)
        recs[dtype] = jax.jit(simulate.rollout, static_argnums=3)(ex.params, ex.world, jax.random.key(0), ex.shape)
        n_steps = ex.shape.n_updates * ex.shape.substeps
    lo, hi = recs["float32"], recs["float64"]
    bound = 10.0 * math.sqrt(n_steps) * EPS32  # 5.3e-5
    for field in ("q", "qd", "q_v", "tau_cmd", "delta", "delta_raw", "energy", "ee_pos", "ee_twist"):
        a, b = np.asarray(getattr(lo, field)), np.asarray(getattr(hi, field))
        assert a.dtype == np.float32, f"{field} is {a.dtype}: the float32 path must stay float32"
        scale = np.abs(b).max()
        err = np.abs(a - b).max()
        assert err <= bound * scale, f"{field}: max error {err:.3g} = {err / scale:.2g} of its scale {scale:.3g}"
    assert np.abs(np.asarray(hi.q[-1]) - np.asarray(hi.q[0])).max() > 0.3, "the arm must move"


#: per metric: the scale its float32 error is measured against (units of the metric)
SCALES = {
    "final_error": math.pi,  # rad: q's error, q ~ π
    "final_reference_gap": math.pi,
    "tracking_error_integral": math.pi * 1.0,  # rad·s over the 1 s rollout
    "min_distance": 1.0,  # m: the arm's reach
    "min_dsm": 100.0,  # Δ up to ~70 here
    "contact_energy_ratio_max": 1.0,
    "energy_margin": 1.0,  # 1 − contact_energy_ratio_max
    "contact_speed_max": 1.0,  # m/s
    "contact_time": 0.1,  # s: ~100 float32 plant steps summed
    # excess over a limit, in the limit's units
    "violation_torque": 100.0,  # N·m
    "violation_joint": math.pi,  # rad
    "violation_joint_speed": 3.0,  # rad/s
    "violation_ee_linear_speed": 2.0,  # m/s
    "violation_ee_angular_speed": 3.0,  # rad/s
    "violation_wall": 1.0,  # m
    "violation_obstacle": 1.0,  # m
}
#: metrics that count updates: the same, but for one or two updates at a threshold
COUNTED = {"standstill_fraction": 2 / 100, "contact_count": 0, "contact_robot_moving": 0,
           "first_contact_robot_moving": 0, "nonfinite": 0}


def test_float32_evaluate_matches_float64_on_sampled_people():
    """2 parameter sets x 2 sampled people (intrusions, 1 s, N = 1000 plant steps): each
    continuous metric within √N·ε of its scale (:data:`SCALES`; measured: final_error
    7e-7 rad, min_distance 1e-7 m, min_dsm 1.6e-5, 16x to 37x below); counted metrics
    equal (standstill: ±2 updates of 100).

    The people are sampled once, in float64, and cast: float32 draws of the same key
    are other numbers, so each dtype would sample other people."""
    from erg_jax.law import dynamics

    overrides = ["scenario.duration=1.0"]
    keys = jax.random.split(jax.random.key(5), 2)
    ex64 = _build("exp5", overrides, "float64")
    hp = human.default_human(np.asarray(dynamics.points(ex64.params.model, ex64.world.q0)), jnp.float64)
    hp = dataclasses.replace(hp, weights=jnp.asarray([0.0, 1.0, 0.0, 0.0]))  # intrusions: they reach the arm
    ex64, tracks = config.with_people(ex64, keys, hp)
    out = {}
    for dtype in ("float64", "float32"):
        ex = ex64 if dtype == "float64" else dataclasses.replace(
            _build("exp5", overrides, dtype), shape=ex64.shape, body_mass=ex64.body_mass, energy_limit=ex64.energy_limit)
        params = evaluate.stack_params(ex.params, {"kappa_s": [150.0, 40.0], "zeta_s": [0.4, 0.25]})
        out[dtype] = evaluate.evaluate(ex, params, jax.tree.map(lambda x: x.astype(ex.dtype), tracks), keys)
    lo, hi = out["float32"], out["float64"]
    bound = math.sqrt(ex64.shape.n_updates * ex64.shape.substeps) * EPS32  # 3.8e-6
    assert np.asarray(hi["min_distance"]).min() < 0.1, "the people must come within 10 cm of the arm"
    for name, scale in SCALES.items():
        a, b = np.asarray(lo[name], np.float64), np.asarray(hi[name], np.float64)
        err = np.abs(a - b).max()
        assert err <= bound * scale, f"{name}: {a.ravel()} vs {b.ravel()}: error {err:.3g} > {bound * scale:.3g}"
    for name, tol in COUNTED.items():
        np.testing.assert_allclose(np.asarray(lo[name], np.float64), np.asarray(hi[name], np.float64), atol=tol,
                                   rtol=0, err_msg=name)
    # steps: the same mean settling time to one update (or unsettled in both); no walls and no
    # contact solver here: the same infinities and NaNs
    t32, t64 = np.asarray(lo["time_to_target_mean"], np.float64), np.asarray(hi["time_to_target_mean"], np.float64)
    np.testing.assert_array_equal(np.isnan(t32), np.isnan(t64))
    np.testing.assert_allclose(t32[~np.isnan(t32)], t64[~np.isnan(t64)], atol=ex64.t_erg + 1e-9)
    np.testing.assert_array_equal(lo["time_to_target_unsettled"], hi["time_to_target_unsettled"])
    np.testing.assert_array_equal(lo["min_wall_distance"], hi["min_wall_distance"])
    np.testing.assert_array_equal(lo["contact_force_max"], hi["contact_force_max"])
    # the first onset: the same plant step (or none in both)
    f32, f64 = np.asarray(lo["first_contact_time"], np.float64), np.asarray(hi["first_contact_time"], np.float64)
    np.testing.assert_array_equal(np.isinf(f32), np.isinf(f64))
    np.testing.assert_allclose(f32[np.isfinite(f32)], f64[np.isfinite(f64)], atol=1e-6)
    # the signed plant margins, dimensionless (a metre-scale error x 10, a torque's x 1/12 per N·m): within
    # 10x the bound; +inf (nothing to violate) in both at once; the same binding class
    m32, m64 = np.asarray(lo["plant_margins"], np.float64), np.asarray(hi["plant_margins"], np.float64)
    np.testing.assert_array_equal(np.isinf(m32), np.isinf(m64))
    assert np.abs(m32[np.isfinite(m32)] - m64[np.isfinite(m64)]).max() <= 10 * bound
    assert np.abs(np.asarray(lo["plant_margin"], np.float64) - np.asarray(hi["plant_margin"])).max() <= 10 * bound
    np.testing.assert_array_equal(lo["plant_margin_class"], hi["plant_margin_class"])
    # the harm score of a robot-moving contact, m: +inf (no sphere or capsule) in both at once, and with
    # the onsets on the same plant step (above) a max/min of metre-scale values: within the bound
    for score in ("moving_contact_margin", "first_contact_moving_margin"):
        h32, h64 = np.asarray(lo[score], np.float64), np.asarray(hi[score], np.float64)
        np.testing.assert_array_equal(np.isinf(h32), np.isinf(h64))
        assert np.isfinite(h64).any(), f"the people must be seen by the harm score {score}"
        assert np.abs(h32[np.isfinite(h32)] - h64[np.isfinite(h64)]).max() <= bound, score
    checked = set(SCALES) | set(COUNTED) | {"time_to_target_mean", "time_to_target_unsettled", "min_wall_distance", "contact_force_max",
                                            "first_contact_time", "plant_margins", "plant_margin", "plant_margin_class",
                                            "moving_contact_margin", "first_contact_moving_margin"}
    assert checked == set(hi), f"metrics not compared: {sorted(set(hi) ^ checked)}"
