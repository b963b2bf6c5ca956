"""Every form of the rollout's plant step (erg_jax.sim.step.FORMS, dispatched by
erg_jax.sim.step.step) against the array form (float64; the Pallas kernel in interpret mode on
this CPU): one 1 kHz step of a mismatched, frictional plant with a wall, a sphere and a capsule
(the PD+g command, the step, the twist, every distance, approach speed and effective mass), over
random states whose closest links differ, every form in one program (the parametrisation is the
tuple itself: a form added to it is run here); whole rollouts of the sweep workload with sampled
people and a lagged torque in the element-wise plant step and in the Pallas prediction kernel,
each against one array-form reference; bad forms named."""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.errors import ConfigError, InputError
from erg_jax.law import dynamics, geometry, robot
from erg_jax.law import settings as settings_lib
from erg_jax.law.params import Obstacles
from erg_jax.sim import plant as plant_lib
from erg_jax.sim import rollout as simulate
from erg_jax.sim import step as plant_step
from paths import REPO as ROOT

Q0 = np.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def _world():
    jax.config.update("jax_enable_x64", True)
    cfg = config.load(ROOT / "configs" / "exp6.toml", [])
    params, structure = settings_lib.law(cfg.controller, jnp.float64)
    # the true robot differs from the controller's model: heavier payload, friction, damping, armature
    true = robot.RobotConfig(payload_mass=3.1, payload_com=(0.01, 0.0, 0.04), armature=(0.1,) * 7,
                             damping=(0.5,) * 7, friction_scale=1.0)
    plant = plant_lib.jax_plant(true, jnp.float64)
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    # one of each: the element-wise step's compile grows with every obstacle (two of each: 20 s
    # here, one: 10 s); its loops over two of each are compared, every Record field, in
    # test_rollout_equals_the_array_form[physics-elementwise] (SWEEP_WORKLOAD)
    obstacles = Obstacles(wall_normal=f([[-1.0, 0.0, 0.0]]), wall_offset=f([0.4]),
                          sphere_center=f([[0.55, 0.25, 0.80]]), sphere_radius=f([0.10]),
                          capsule_start=f([[0.80, 0.20, 0.55]]), capsule_end=f([[0.60, 0.15, 0.40]]),
                          capsule_radius=f([0.05]))
    return params, structure, plant, obstacles


NAMES = ("q_next", "qd_next", "tau_cmd", "tau_in", "tau_applied", "twist", "wall", "dist", "speed", "mass")


def _flat(out):
    """A step's returns as the arrays of :data:`NAMES` (the next PlantState's q and q̇ first)."""
    return (out[0].q, out[0].qd, *out[1:])


@pytest.fixture(scope="module")
def small_step():
    """32 random states of a mismatched plant with a wall, a sphere and a capsule (``_world``),
    and every form's step of them, in one program (one compile for all of them): form → the
    arrays of :data:`NAMES`."""
    params, structure, plant, obstacles = _world()
    rng = np.random.default_rng(7)
    n = 32
    q = jnp.asarray(Q0 + 0.6 * rng.standard_normal((n, 7)))
    qd = jnp.asarray(1.0 * rng.standard_normal((n, 7)))
    q_v = q + 0.3 * jnp.asarray(rng.standard_normal((n, 7)))
    prev = jnp.asarray(20.0 * rng.standard_normal((n, 7)))  # some beyond τ_max (joints 5-7): saturated
    lagged = jnp.asarray(np.arange(n) % 2 == 0)

    def every_form(*a):
        q, qd, q_v, prev, lagged = a
        state = plant_lib.PlantState(q=q, qd=qd)
        return {form: _flat(plant_step.step(form, plant, params, structure, state, q_v, prev, lagged, obstacles))
                for form in plant_step.FORMS}

    jaxpr = str(jax.make_jaxpr(lambda *a: plant_step.step("kernel", plant, params, structure,
                                                           plant_lib.PlantState(q=a[0], qd=a[1]), *a[2:], obstacles))(
        q[0], q[0], q[0], q[0], True))
    assert "pallas_call" in jaxpr, "the kernel must be what runs"
    out = jax.jit(jax.vmap(every_form))(q, qd, q_v, prev, lagged)
    return out, (params, structure, plant, obstacles, q)


@pytest.mark.parametrize("form", plant_step.FORMS)
def test_one_step_equals_the_array_form(small_step, form):
    """Each form's plant step on 32 random states, every output against the array form's to
    1e-10 (the array form against itself, its speeds of both signs and its masses checked). The
    kernel runs ``step_lists``, the element-wise step itself; ``elementwise.step`` stacks the same
    lists. Fails where a form saturates, lags or damps otherwise, or judges the contact otherwise
    (planted: ``step_lists``'s direction u = p − t instead of t − p, for both forms: speed)."""
    out, _ = small_step
    want = out["array"]
    for name, a, b in zip(NAMES, out[form], want):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and np.isfinite(b).all(), name
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10, err_msg=f"{form}: {name}")
    assert np.asarray(want[8]).std() > 0.1 and np.asarray(want[9]).min() > 0.0  # speeds of both signs, masses


def test_the_states_cover_most_closest_links(small_step):
    """The step tests reach most links as the closest one (the Jacobian's masked columns)."""
    _, (params, structure, plant, obstacles, q) = small_step
    points = jax.vmap(lambda x: dynamics.kinematics(plant.arm, x).points)(q)
    closest = set()
    r = plant.link_radii
    for p in points:
        for c in obstacles.sphere_center:
            closest.add(int(np.argmin([geometry.point_segment_distance(c, p[i], p[i + 1])[0] - r[i] for i in range(7)])))
        for a, b in zip(obstacles.capsule_start, obstacles.capsule_end):
            closest.add(int(np.argmin([geometry.segment_segment_distance(p[i], p[i + 1], a, b)[0] - r[i]
                                       for i in range(7)])))
    assert len(closest) >= 5, closest


#: the sweep workload (Exp 6, sampled people, link capsules, every constraint class; float64),
#: 0.1 s, the torque lagged one step; a second wall (a ceiling) and the person's hand, so that the
#: forms' loops over several of each obstacle (two walls, the head and the hand, the two arm
#: capsules) are compared here
SWEEP_WORKLOAD = ["scenario.duration=0.1", "human.start=0.0", "human.hand=true", "plant.dtype='float64'", "plant.latency=1",
                  "scenario.walls=[{normal=[-1.0, 0.0, 0.0], offset=0.4}, {normal=[0.0, 0.0, 1.0], offset=1.3}]",
                  "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']",
                  "erg.link_radii=[0.135, 0.110, 0.110, 0.086, 0.086, 0.085, 0.112]"]
#: each form against the array form: the overrides that select it, and the Record fields compared
#: with their absolute tolerance (None: every field, rtol = atol = 1e-9)
FORMS = {
    "physics-elementwise": ("plant.physics_form='elementwise'", None),  # the kernel runs the same step_lists
    "prediction-kernel": ("plant.prediction_form='kernel'", {"q": 1e-10, "q_v": 1e-10, "delta": 1e-8, "tau_cmd": 1e-8}),
}
# The element-wise prediction (plant.prediction_form='elementwise') is not rolled out here: the Pallas
# kernel above runs its code (elementwise.state_margin_list, over the workload's two walls, spheres and
# capsules), and dsm.margin in every form is compared with the array form in test_forms (14 s less)


def _workload_rollouts(extra: list[str]):
    base = config.build(config.load(ROOT / "configs" / "exp6.toml", SWEEP_WORKLOAD + extra), backend="jax")
    keys = jax.random.split(jax.random.key(3), 2)
    ex, tracks = config.with_people(base, keys)

    def one(obs, key):
        return simulate.rollout(ex.params, dataclasses.replace(ex.world, obstacles=obs), key, ex.shape)

    return base, jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(tracks, keys))


@pytest.fixture(scope="module")
def array_rollouts():
    """The array form's rollouts of two sampled people on the sweep workload (compiled once
    for the two forms compared with it)."""
    return _workload_rollouts([])[1]


@pytest.mark.parametrize("form", FORMS)
def test_rollout_equals_the_array_form(array_rollouts, form):
    """The evaluator's workload vmapped over two sampled people, in the element-wise plant
    step and in the Pallas prediction kernel: the Record agrees with the array form's."""
    override, fields = FORMS[form]
    base, ours = _workload_rollouts([override])
    selected = {"physics-elementwise": base.shape.physics_form == "elementwise",
                "prediction-kernel": base.shape.structure.prediction_form == "kernel"}
    assert selected[form] and sum(selected.values()) == 1, selected
    want = array_rollouts
    assert np.abs(want.q_v[:, -1] - want.q_v[:, 0]).max() > 1e-4, "q_v must move"
    if fields is None:
        for field in dataclasses.fields(simulate.Record):
            a, b = getattr(ours, field.name), getattr(want, field.name)
            if b.dtype == bool or np.issubdtype(b.dtype, np.integer):
                np.testing.assert_array_equal(a, b, err_msg=field.name)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, equal_nan=True, err_msg=field.name)
    else:
        for f, tol in fields.items():
            np.testing.assert_allclose(getattr(ours, f), getattr(want, f), rtol=0, atol=tol, err_msg=f)


def test_bad_forms_are_named():
    with pytest.raises(InputError, match=r"^RolloutShape.physics_form = 'fused': allowed: \['array', 'elementwise', 'kernel'\]$"):
        simulate.RolloutShape(structure=None, n_updates=1, physics_form="fused")
    cfg = config.load(ROOT / "configs" / "exp1.toml", ["plant.physics_form='elementwise'"])
    with pytest.raises(ConfigError, match="plant.physics_form.*JAX plant"):
        config.build(cfg, backend="mjx")
    with pytest.raises(ConfigError, match="physics_form"):
        config.load(ROOT / "configs" / "exp1.toml", ["plant.physics_form='fused'"])


def test_gradient_refinement_differentiates_the_element_wise_forms(small_step):
    """No derivatives pass through a Pallas kernel, so erg-jax tune's gradient refinement
    swaps both kernels for the element-wise forms they run; the element-wise step's jitted
    gradient equals central differences of the array form."""
    from erg_jax.batch.search import refine

    cfg = config.load(ROOT / "configs" / "exp1.toml", ["plant.prediction_form='kernel'", "plant.physics_form='kernel'"])
    ex = config.build(cfg, backend="jax")
    shape = refine.differentiable(ex).shape
    assert (shape.structure.prediction_form, shape.physics_form) == ("elementwise", "elementwise")
    _, (params, structure, plant, obstacles, q) = small_step

    def loss(form):
        def f(x):
            out = plant_step.step(form, plant, params, structure, plant_lib.PlantState(q=x, qd=0.5 * x), x + 0.2, x,
                                  False, obstacles)
            return sum(jnp.sum(jnp.sin(o)) for o in jax.tree.leaves(out))
        return f

    with pytest.raises(Exception, match="[Ll]inearization|differentiat|JVP|jvp"):
        jax.grad(loss("kernel"))(q[0])
    # jit matters: jnp.minimum's derivative (an equality test) was lost here under jit (scalar.minimum)
    ours = np.asarray(jax.jit(jax.grad(loss("elementwise")))(q[0]))
    eps = 1e-6  # central differences of the array form, the 14 evaluations in one vmapped call
    xs = q[0][None] + eps * jnp.concatenate([jnp.eye(7), -jnp.eye(7)])
    values = np.asarray(jax.jit(jax.vmap(loss("array")))(xs))
    want = (values[:7] - values[7:]) / (2 * eps)
    assert np.abs(want).max() > 1.0
    np.testing.assert_allclose(ours, want, rtol=1e-6, atol=1e-6)
