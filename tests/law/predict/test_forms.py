"""Every form of the DSM's prediction (erg_jax.law.params.PREDICTION_FORMS, dispatched by
erg_jax.law.predict.predict) against the array form in float64: Δ's terms with every constraint
class, moving obstacles and the sample margin, each form in nested vmaps over a batch that fills
several kernel programs and a padded last one (the element-wise form call by call), against a
loop of single array-form calls (the parametrisation is the tuple itself: a form added to it is
run here). Then the element-wise
form's pieces: M, C q̇, g, the points and the flange twist, the segment distances, and the min /
max whose derivatives survive jit (erg_jax.law.predict.scalar); bad structure values named. A
vmapped rollout of the evaluator's workload in these forms: tests/sim/step/test_physics.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.errors import ConfigError, InputError
from erg_jax.law import dsm, dynamics, geometry, robot
from erg_jax.law import predict
from erg_jax.law import settings as settings_lib
from erg_jax.law.params import PREDICTION_FORMS, LawStructure, Obstacles
from erg_jax.law.predict import elementwise
from erg_jax.law.predict.scalar import max_of, min_of
from paths import REPO as ROOT

#: the batch every form runs: 3 x 5 arms (the pairs axis and an inner one, e.g. the step check's
#: fractions; q_v shared by the inner axis), 4 arms per kernel program: 4 programs, the last padded
OUTER, INNER, ARMS_PER_PROGRAM = 3, 5, 4
#: the forms run call by call rather than in nested vmaps: the element-wise graph compiles several
#: times longer vmapped (measured on 2 loaded cores: 129 s, against under 31 s for its single call
#: and the array form's together), and its batching is JAX's own vmap; every other form (a form
#: added to the tuple too) runs batched
ONE_BY_ONE = ("elementwise",)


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
    rng = np.random.default_rng(4)
    q0 = jnp.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    states = (q0[None, None] + 0.2 * jnp.asarray(rng.standard_normal((OUTER, INNER, 7))),
              jnp.asarray(0.5 * rng.standard_normal((OUTER, INNER, 7))),
              q0[None] + 0.3 * jnp.asarray(rng.standard_normal((OUTER, 7))))
    return params, structure, obstacles, velocities, states


def _terms(params, structure, obstacles, velocities):
    return lambda q, qd, q_v: dsm.margin(params, structure, q, qd, q_v, obstacles, velocities).terms


@pytest.fixture(scope="module")
def reference(law):
    """The array form's Δ terms of each arm alone: a loop of single jitted calls (one program)."""
    params, structure, obstacles, velocities, (qs, qds, q_vs) = law
    assert structure.prediction_form == "array"
    one = jax.jit(_terms(params, structure, obstacles, velocities))
    out = np.asarray([[one(qs[i, j], qds[i, j], q_vs[i]) for j in range(INNER)] for i in range(OUTER)])
    assert np.isfinite(out).all() and (out[..., :7] != 0).all(), "every class active, so each is compared"
    return out


def test_every_form_has_its_module():
    """The dispatch table is the tuple of forms, in its order (a form added to PREDICTION_FORMS
    without a module fails here, and in the parametrised test below)."""
    assert tuple(predict.FORMS) == PREDICTION_FORMS


@pytest.mark.parametrize("form", PREDICTION_FORMS)
def test_every_form_equals_the_array_form(law, reference, form):
    """Each form's Δ terms, in nested vmaps (:data:`ONE_BY_ONE`: a jitted single call per arm),
    against the array form's of each arm alone, to 1e-9 (measured: ~1e-15 between the array forms,
    ~1e-12 element-wise). Fails where a form drops a term's sample slack (planted: the window
    form's margins without it), moves the obstacles by the wrong time, or mis-batches (the
    kernel's vmap rule; the array form's batch against its single calls)."""
    params, structure, obstacles, velocities, (qs, qds, q_vs) = law
    s = dataclasses.replace(structure, prediction_form=form, kernel_block=ARMS_PER_PROGRAM)
    one = _terms(params, s, obstacles, velocities)
    if form == "kernel":
        assert "pallas_call" in str(jax.make_jaxpr(one)(qs[0, 0], qds[0, 0], q_vs[0])), "the kernel must be what runs"
    if form in ONE_BY_ONE:
        single = jax.jit(one)
        ours = np.asarray([[single(qs[i, j], qds[i, j], q_vs[i]) for j in range(INNER)] for i in range(OUTER)])
    else:
        ours = np.asarray(jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, 0, None)), in_axes=(0, 0, 0)))(qs, qds, q_vs))
    for i in range(OUTER):
        for j in range(INNER):
            np.testing.assert_allclose(ours[i, j], reference[i, j], rtol=0, atol=1e-9,
                                       err_msg=f"{form} vs the array form [{i}, {j}]")


def test_bad_structure_values_are_named():
    with pytest.raises(InputError, match=r"^LawStructure.prediction_form = 'fused': allowed: \['array', 'window', "
                                         r"'elementwise', 'kernel'\]$"):
        LawStructure(prediction_form="fused")
    with pytest.raises(InputError, match=r"^LawStructure.solver = 'qr': allowed: \['auto', 'cholesky', 'lu'\]$"):
        LawStructure(solver="qr")
    with pytest.raises(InputError, match=r"^LawStructure.kernel_block = 12: must be a power of two"):
        LawStructure(kernel_block=12)
    with pytest.raises(ConfigError, match="prediction_form"):
        config.load(ROOT / "configs" / "exp1.toml", ["plant.prediction_form='fused'"])
    for form in PREDICTION_FORMS:  # the config's choices are the tuple
        assert config.load(ROOT / "configs" / "exp1.toml", [f"plant.prediction_form='{form}'"]).plant[
            "prediction_form"] == form


@pytest.mark.parametrize("cfg", [
    robot.RobotConfig(),
    robot.RobotConfig(payload_mass=1.2, payload_com=(0.02, -0.01, 0.04), payload_inertia=(0.003, 0.002, 0.001, 0.0, 0.0, 0.0),
                      armature=(0.2, 0.15, 0.1, 0.1, 0.05, 0.05, 0.02)),
])
def test_terms_equal_the_array_form(cfg):
    jax.config.update("jax_enable_x64", True)
    model = dynamics.arm_model(cfg, jnp.float64)
    rng = np.random.default_rng(5)
    run = jax.jit(elementwise.terms)  # the model traced: both robots share one compilation
    for _ in range(4):
        q, qd = jnp.asarray(rng.uniform(-2.5, 2.5, 7)), jnp.asarray(rng.uniform(-2.0, 2.0, 7))
        mass, coriolis, grav, points, twist = run(model, q, qd)
        m_ref, c_ref, g_ref, kin = dynamics.dynamics_terms(model, q, qd)
        full = np.array([[mass[max(i, j)][min(i, j)] for j in range(7)] for i in range(7)])
        np.testing.assert_allclose(full, m_ref, rtol=0, atol=1e-12, err_msg="M")
        np.testing.assert_allclose(np.asarray(coriolis), c_ref, rtol=0, atol=1e-12, err_msg="C q̇")
        np.testing.assert_allclose(np.asarray(grav), g_ref, rtol=0, atol=1e-11, err_msg="g")
        np.testing.assert_allclose(np.asarray(points), kin.points, rtol=0, atol=1e-14, err_msg="points")
        twist_ref = dynamics.ee_jacobian(model, q, kin) @ qd
        np.testing.assert_allclose(np.concatenate([np.asarray(twist[0]), np.asarray(twist[1])]), twist_ref,
                                   rtol=0, atol=1e-13, err_msg="twist")


def test_segment_distances_equal_the_geometry_module_on_hard_cases():
    """Random pairs, parallel and anti-parallel overlapping segments, a degenerate (point)
    segment on either side, and touching ends: the same distances as erg_jax.law.geometry."""
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(9)
    a = rng.standard_normal((6, 4, 3))
    a[0, 3] = a[0, 2] + 2.0 * (a[0, 1] - a[0, 0])  # parallel, overlapping
    a[1, 3] = a[1, 2] - 0.5 * (a[1, 1] - a[1, 0])  # anti-parallel
    a[2, 1] = a[2, 0]  # the first segment a point
    a[3, 3] = a[3, 2]  # the second a point
    a[4, 2] = a[4, 1]  # touching ends
    a = jnp.asarray(a)
    tiny, eps = float(jnp.finfo(jnp.float64).eps) ** 2, float(jnp.finfo(jnp.float64).eps)
    vec = lambda v: (v[0], v[1], v[2])  # noqa: E731
    ours = jax.vmap(lambda s: elementwise.segment_segment_distance(vec(s[0]), vec(s[1]), vec(s[2]), vec(s[3]), tiny, eps))(a)
    want = jax.vmap(lambda s: geometry.segment_segment_distance(s[0], s[1], s[2], s[3])[0])(a)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(want), rtol=0, atol=1e-14, err_msg="segment-segment")
    assert float(want[4]) < 1e-12 and float(want.min()) >= 0.0  # touching: 0 up to rounding
    ours = jax.vmap(lambda s: elementwise.point_segment_distance(vec(s[0]), vec(s[1]), vec(s[2]), tiny))(a)
    want = jax.vmap(lambda s: geometry.point_segment_distance(s[0], s[1], s[2])[0])(a)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(want), rtol=0, atol=1e-14, err_msg="point-segment")


def test_min_of_and_max_of_are_jnp_min_and_max_with_a_one_hot_derivative():
    """Values equal jnp.min / jnp.max on random arrays along either axis (ties and NaN
    included), and the derivative is 1 at the first extreme element and 0 elsewhere, ties too
    (jnp.min's shares a tie: 1/count, the division that rounding under jit can make 0/0), also
    under jit and vmap."""
    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.integers(-3, 4, size=(6, 5)).astype(np.float64))  # many ties
    for axis in (0, 1, -1):
        np.testing.assert_array_equal(min_of(x, axis), jnp.min(x, axis=axis))
        np.testing.assert_array_equal(max_of(x, axis), jnp.max(x, axis=axis))
    with_nan = x.at[2, 3].set(jnp.nan)
    assert np.isnan(min_of(with_nan, -1)[2]) and np.isnan(max_of(with_nan, -1)[2])
    np.testing.assert_array_equal(np.delete(np.asarray(min_of(with_nan, -1)), 2), np.delete(np.asarray(jnp.min(x, -1)), 2))
    row = jnp.asarray([2.0, -1.0, 4.0, -1.0, 0.5])
    g_min = np.asarray(jax.grad(min_of)(row))
    g_max = np.asarray(jax.grad(max_of)(row))
    np.testing.assert_array_equal(g_min, [0.0, 1.0, 0.0, 0.0, 0.0])  # the first of the tied minima
    np.testing.assert_array_equal(g_max, [0.0, 0.0, 1.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(jax.grad(jnp.min)(row)), [0.0, 0.5, 0.0, 0.5, 0.0])  # what it replaces
    rows = jnp.stack([row, -row])
    np.testing.assert_array_equal(jax.jit(jax.vmap(jax.grad(min_of)))(rows), [g_min, [0.0, 0.0, 1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(jax.jacfwd(lambda a: min_of(a, 0))(x)[0], np.eye(6)[int(np.argmin(x[:, 0]))][:, None]
                                  * np.eye(5)[0][None, :])
