"""Model error drawn per scenario (erg_jax.sim.mismatch): the [mismatch] table, the draws,
and the applied plant against MuJoCo C's mj_step of the model built with those values."""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.stats

from erg_jax import config
from erg_jax.errors import ConfigError
from erg_jax.fields import Checker
from erg_jax.law import dynamics, robot, settings
from erg_jax.sim import mismatch, plant
from erg_jax.sim import rollout as simulate

from mj_reference import full_mass, gaz_friction_np, gravity
from paths import REPO

T_ERG = 0.01
EXP1 = REPO / "configs" / "exp1.toml"
#: the base true robot: its payload (and payload inertia) differ from what is drawn
BASE = robot.RobotConfig(payload_mass=2.5, payload_com=(0.01, -0.02, 0.03),
                         payload_inertia=(0.004, 0.005, 0.003, 0.0005, -0.0004, 0.0002))
#: wide ranges of every plant field, so that a drawn plant is far from BASE
WIDE = {"payload_mass": {"min": 0.5, "max": 5.0}, "payload_com_x": {"min": -0.05, "max": 0.05},
        "payload_com_y": {"min": -0.05, "max": 0.05}, "payload_com_z": {"min": 0.0, "max": 0.1},
        "friction_scale": {"min": 0.5, "max": 1.5}, "damping": {"min": 0.1, "max": 2.0},
        "armature": {"min": 0.01, "max": 0.1}}


def _spec(raw):
    return mismatch.MISMATCH.validate(raw, Checker("sweep.toml"))


def _error(raw) -> str:
    with pytest.raises(ConfigError) as e:
        _spec(raw)
    return str(e.value)


def _true_robot(values, base=BASE) -> robot.RobotConfig:
    """The RobotConfig that holds one scenario's drawn plant values (the reference's input)."""
    v = {k: float(x) for k, x in values.items()}
    com = tuple(v.get(f"payload_com_{a}", base.payload_com[i]) for i, a in enumerate("xyz"))
    return dataclasses.replace(
        base, payload_mass=v.get("payload_mass", base.payload_mass), payload_com=com,
        friction_scale=v.get("friction_scale", base.friction_scale),
        damping=(v["damping"],) * 7 if "damping" in v else base.damping,
        armature=(v["armature"],) * 7 if "armature" in v else base.armature)


def _world(the_plant) -> simulate.World:
    q0 = jnp.asarray(robot.Q0)
    return simulate.World(q0=q0, ref_q=q0[None], ref_start=jnp.zeros((1,), jnp.int32), obstacles=None,
                          plant=the_plant)


def _scenario(values, s):
    return {k: v[s] for k, v in values.items()}


# --- the [mismatch] table ---------------------------------------------------------------

def test_fixed_values_and_ranges():
    spec = _spec({"seed": 3, "count": 16, "payload_mass": 3.0, "control_latency": 1,
                  "damping": {"min": 0.1, "max": 0.5}})
    assert spec == {"seed": 3, "count": 16, "preset": "",
                    "ranges": {"payload_mass": [3.0, 3.0], "damping": [0.1, 0.5], "control_latency": [1, 1]}}
    assert list(spec["ranges"]) == ["payload_mass", "damping", "control_latency"]  # FIELDS order
    assert _spec({}) == {"seed": 0, "count": None, "preset": "", "ranges": {}}


def test_preset_merged_and_overridden():
    spec = _spec({"preset": "realistic", "payload_mass": {"min": 1.0, "max": 2.0}, "damping": 0.3})
    expect = {n: [r["min"], r["max"]] for n, r in mismatch.REALISTIC.items()}
    expect.update(payload_mass=[1.0, 2.0], damping=[0.3, 0.3])
    assert spec["ranges"] == expect
    assert list(spec["ranges"]) == [f.name for f in mismatch.FIELDS]


def test_realistic_preset_is_inside_the_bounds():
    for f in mismatch.FIELDS:
        r = mismatch.REALISTIC[f.name]
        assert f.lo <= r["min"] <= r["nominal"] <= r["max"] <= f.hi, f.name
    _spec({"preset": "realistic"})  # and it validates


@pytest.mark.parametrize("raw, message", [
    ({"payload_mas": 1.0}, "sweep.toml: mismatch.payload_mas = 1.0: unknown key; did you mean 'payload_mass'? "),
    ({"damping": {"min": 0.5, "max": 0.1}},
     "sweep.toml: mismatch.damping = {'min': 0.5, 'max': 0.1}: min (0.5) must be <= max (0.1)"),
    ({"payload_mass": 60.0}, "sweep.toml: mismatch.payload_mass = 60.0: must be <= 50.0"),
    ({"friction_scale": {"min": -0.1, "max": 1.0}}, "sweep.toml: mismatch.friction_scale.min = -0.1: must be >= 0.0"),
    ({"control_latency": 0.5}, "sweep.toml: mismatch.control_latency = 0.5: must be an integer"),
    ({"control_latency": {"min": 0, "max": 1.0}}, "sweep.toml: mismatch.control_latency.max = 1.0: must be an integer"),
    ({"control_latency": 2}, "sweep.toml: mismatch.control_latency = 2: must be an integer <= 1"),
    ({"armature": {"min": 0.0}}, "sweep.toml: mismatch.armature = {'min': 0.0}: a range needs both min and max"),
    ({"armature": {"min": 0.0, "max": 0.1, "mean": 0.05}}, "sweep.toml: mismatch.armature.mean = 0.05: unknown key"),
    ({"sensing_noise": "small"}, "sweep.toml: mismatch.sensing_noise = 'small': must be a number in [0.0, 0.5] m"),
    ({"preset": "pessimistic"}, "sweep.toml: mismatch.preset = 'pessimistic': must be one of ['', 'realistic']"),
    ({"count": 0}, "sweep.toml: mismatch.count = 0: must be an integer >= 1"),
])
def test_bad_tables_are_named(raw, message):
    assert _error(raw).startswith(message)


def test_sensing_delay_must_be_whole_periods():
    cfg = config.load(EXP1)
    assert cfg.erg["t_erg"] == T_ERG
    c = Checker("sweep.toml")
    mismatch.check_config(_spec({"sensing_delay": {"min": 0.0, "max": 0.03}}), cfg, c)  # whole periods pass
    mismatch.check_config(_spec({"preset": "realistic"}), cfg, c)
    with pytest.raises(ConfigError) as e:
        mismatch.check_config(_spec({"sensing_delay": 0.015}), cfg, c)
    assert str(e.value) == "sweep.toml: mismatch.sensing_delay = 0.015: must be a whole multiple of erg.t_erg = 0.01 s"
    with pytest.raises(ConfigError) as e:
        mismatch.check_config(_spec({"sensing_delay": {"min": 0.01, "max": 0.025}}), cfg, c,
                              prefix="validation.mismatch")
    assert str(e.value) == ("sweep.toml: validation.mismatch.sensing_delay.max = 0.025: must be a whole multiple of "
                            "erg.t_erg = 0.01 s")


# --- draws ------------------------------------------------------------------------------

DRAWN = {"seed": 5, "preset": "realistic", "sensing_delay": {"min": 0.0, "max": 0.05},
         "control_latency": {"min": 0, "max": 1}, "damping": {"min": 0.0, "max": 2.0}, "payload_mass": 3.0}


def test_draw_is_reproducible_and_depends_on_scenario_only():
    spec = _spec(DRAWN)
    a, b = mismatch.draw(spec, 8, 11, T_ERG), mismatch.draw(spec, 8, 11, T_ERG)
    assert list(a) == list(spec["ranges"])
    for k in a:
        assert a[k].shape == (8,) and a[k].dtype == np.float64, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    short = mismatch.draw(spec, 3, 11, T_ERG)
    for k in a:
        np.testing.assert_array_equal(short[k], a[k][:3], err_msg=f"{k}: scenario s depends on n")
    alone = mismatch.draw(_spec({"seed": 5, "damping": {"min": 0.0, "max": 2.0}}), 8, 11, T_ERG)
    np.testing.assert_array_equal(alone["damping"], a["damping"], err_msg="a value depends on the other fields")
    other_stream = mismatch.draw(spec, 8, 12, T_ERG)
    other_seed = mismatch.draw(_spec({**DRAWN, "seed": 6}), 8, 11, T_ERG)
    for name in ("damping", "payload_com_x", "sensing_noise"):
        assert not np.any(other_stream[name] == a[name]), f"{name}: streams 11 and 12 give equal draws"
        assert not np.any(other_seed[name] == a[name]), f"{name}: seeds 5 and 6 give equal draws"
    np.testing.assert_array_equal(a["payload_mass"], np.full(8, 3.0))  # fixed: itself, every scenario
    np.testing.assert_array_equal(a["control_latency"][:0], mismatch.draw(spec, 0, 11, T_ERG)["control_latency"])
    cols = mismatch.columns(a)
    assert list(cols) == [f"mismatch.{k}" for k in a]
    np.testing.assert_array_equal(cols["mismatch.damping"], a["damping"])


def test_draw_distributions():
    """n = 2000: inside [lo, hi]; a real field uniform (Kolmogorov-Smirnov), a period field
    uniform on the whole multiples of t_erg and a steps field on the integers (chi-square)."""
    n = 2000
    spec = _spec(DRAWN)
    v = mismatch.draw(spec, n, 0, T_ERG)
    for k, (lo, hi) in spec["ranges"].items():
        assert np.all((v[k] >= lo) & (v[k] <= hi)), k
    lo, hi = spec["ranges"]["damping"]
    assert scipy.stats.kstest((v["damping"] - lo) / (hi - lo), "uniform").pvalue > 1e-3
    steps = v["sensing_delay"] / T_ERG
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9, err_msg="sensing_delay off the t_erg grid")
    np.testing.assert_array_equal(np.unique(v["sensing_delay"]), [0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    counts = np.bincount(np.round(steps).astype(int), minlength=6)
    assert scipy.stats.chisquare(counts).pvalue > 1e-3, counts
    np.testing.assert_array_equal(np.unique(v["control_latency"]), [0.0, 1.0])
    assert scipy.stats.chisquare(np.bincount(v["control_latency"].astype(int))).pvalue > 1e-3


# --- the applied plant against MuJoCo C -------------------------------------------------

#: an initial state in motion and a torque sequence (open loop, a few steps)
Q_START = robot.Q0 + np.array([0.1, -0.1, 0.2, 0.1, -0.2, 0.1, 0.3])
QD_START = np.array([0.4, -0.3, 0.5, -0.2, 0.6, -0.5, 0.8])
TORQUES = np.array([[20.0, -30.0, 10.0, 15.0, -3.0, 2.0, 1.0]]) * np.cos(np.arange(5) * 0.7)[:, None]


def _mj_steps(cfg: robot.RobotConfig, n: int):
    """(n + 1, 7) q and q̇ of mj_step from (Q_START, QD_START) under TORQUES, friction as
    the plants apply it (qfrc_applied from q̇ at the start of each step)."""
    m = robot.load_mjmodel(cfg)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = Q_START, QD_START
    qs, qds = [d.qpos.copy()], [d.qvel.copy()]
    for k in range(n):
        d.ctrl[:] = TORQUES[k]
        d.qfrc_applied[:] = gaz_friction_np(d.qvel, cfg.friction_scale)
        mujoco.mj_step(m, d)
        qs.append(d.qpos.copy())
        qds.append(d.qvel.copy())
    return np.array(qs), np.array(qds)


def _plant_steps(the_plant, step, n: int):
    state = the_plant.init(jnp.asarray(Q_START), jnp.asarray(QD_START))
    qs, qds = [np.asarray(state.q)], [np.asarray(state.qd)]
    for k in range(n):
        state = step(the_plant, state, jnp.asarray(TORQUES[k]))
        qs.append(np.asarray(state.q))
        qds.append(np.asarray(state.qd))
    return np.array(qs), np.array(qds)


_step = jax.jit(lambda p, state, tau: p.step(state, tau)[0])


def _draws():
    return mismatch.draw(_spec({"seed": 2, **WIDE}), 2, 0, T_ERG)


@pytest.mark.parametrize("s", [0, 1])
def test_applied_jax_plant_matches_mj_step(s):
    values = _scenario(_draws(), s)
    applied = mismatch.apply(_world(plant.jax_plant(BASE, jnp.float64)), values, BASE).plant
    cfg = _true_robot(values)
    ref_q, ref_qd = _mj_steps(cfg, len(TORQUES))
    q, qd = _plant_steps(applied, _step, len(TORQUES))
    np.testing.assert_allclose(q, ref_q, atol=1e-12, rtol=0, err_msg=f"q, scenario {s}")
    np.testing.assert_allclose(qd, ref_qd, atol=1e-10, rtol=0, err_msg=f"qd, scenario {s}")
    # the drawn plant is not the base one: the base model gives another motion
    base_q, _ = _mj_steps(BASE, len(TORQUES))
    assert np.abs(base_q[-1] - ref_q[-1]).max() > 1e-6


def test_zero_payload_leaves_link7_bare():
    """payload_mass = 0 (a traced value): link 7 as published, the base payload inertia dropped,
    as load_mjmodel does for a RobotConfig without payload."""
    applied = mismatch.apply(_world(plant.jax_plant(BASE, jnp.float64)), {"payload_mass": jnp.asarray(0.0)}, BASE)
    ref_q, ref_qd = _mj_steps(dataclasses.replace(BASE, payload_mass=0.0), len(TORQUES))
    q, qd = _plant_steps(applied.plant, _step, len(TORQUES))
    np.testing.assert_allclose(q, ref_q, atol=1e-12, rtol=0)
    np.testing.assert_allclose(qd, ref_qd, atol=1e-10, rtol=0)


def test_applied_mjx_plant_matches_mj_step():
    """One mjx.step of the applied MJX model against mj_step; its kin_model's mass matrix
    against mj_fullM of the model built with the drawn payload."""
    values = _scenario(_draws(), 0)
    applied = mismatch.apply(_world(plant.mjx_plant(BASE, jnp.float64)), values, BASE).plant
    cfg = _true_robot(values)
    ref_q, ref_qd = _mj_steps(cfg, 1)
    q, qd = _plant_steps(applied, _step, 1)
    np.testing.assert_allclose(q, ref_q, atol=1e-12, rtol=0, err_msg="q after one mjx.step")
    np.testing.assert_allclose(qd, ref_qd, atol=1e-10, rtol=0, err_msg="qd after one mjx.step")
    m = robot.load_mjmodel(cfg)
    d = mujoco.MjData(m)
    d.qpos[:] = Q_START
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(np.asarray(dynamics.mass_matrix(applied.kin_model, jnp.asarray(Q_START))),
                               full_mass(m, d), atol=1e-12, rtol=0, err_msg="kin_model M(q)")
    # what mj_setConst derives from the inertia: subtree masses, and the contact softness and
    # solver scales of the links (the payload picture's body, massless and never colliding, is not)
    mj = applied.mjx_model
    np.testing.assert_allclose(np.asarray(mj.body_subtreemass), m.body_subtreemass, atol=1e-12)
    links = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i + 1}") for i in range(7)]
    np.testing.assert_allclose(np.asarray(mj.body_invweight0)[links], m.body_invweight0[links], rtol=1e-10,
                               err_msg="body_invweight0")
    np.testing.assert_allclose(np.asarray(mj.dof_invweight0), m.dof_invweight0, rtol=1e-10, err_msg="dof_invweight0")
    np.testing.assert_allclose(float(mj.stat.meaninertia), m.stat.meaninertia, rtol=1e-12, err_msg="meaninertia")
    base = robot.load_mjmodel(BASE)
    assert np.abs(base.body_invweight0[links] / m.body_invweight0[links] - 1.0).max() > 0.1  # they did change


# --- traced: vmap and jit ---------------------------------------------------------------

def test_apply_vmapped_equals_a_loop_and_jits():
    values = mismatch.draw(_spec({"seed": 1, "preset": "realistic", **WIDE}), 3, 4, T_ERG)
    world = _world(plant.jax_plant(BASE, jnp.float64))
    one = lambda v: mismatch.apply(world, v, BASE, t_erg=T_ERG)  # noqa: E731
    batch = jax.vmap(one)({k: jnp.asarray(v) for k, v in values.items()})
    jitted = jax.jit(one)
    for s in range(3):
        single = one(_scenario(values, s))
        for (path, a), b, c in zip(jax.tree_util.tree_leaves_with_path(single), jax.tree.leaves(batch),
                                   jax.tree.leaves(jitted(_scenario(values, s)))):
            name = jax.tree_util.keystr(path)
            np.testing.assert_allclose(np.asarray(b)[s], a, atol=1e-15, rtol=0, err_msg=f"vmap, {name}, s = {s}")
            np.testing.assert_allclose(c, a, atol=1e-15, rtol=0, err_msg=f"jit, {name}, s = {s}")
        assert single.sensing_delay.dtype == jnp.int32 and single.control_latency.dtype == jnp.int32
        assert int(single.sensing_delay) == round(values["sensing_delay"][s] / T_ERG)
        assert float(single.sensing_noise) == values["sensing_noise"][s]


def test_apply_to_mjx_with_people_vmaps():
    """A model with people (mocap bodies after the arm's): vmapped = a loop of single applies,
    and each equals MuJoCo's model of the drawn robot with those people."""
    people = robot.PeopleGeometry(sphere_radius=(0.1,), capsule_radius=(0.05,), capsule_length=(0.3,))
    values = {k: jnp.asarray(v) for k, v in _draws().items()}
    world = _world(plant.mjx_plant(BASE, jnp.float64, people=people))
    # jitted, both: eagerly each of apply's ~100 operations is a program of its own to compile
    batch = jax.jit(jax.vmap(lambda v: mismatch.apply(world, v, BASE)))(values).plant
    names = ("body_mass", "body_ipos", "body_subtreemass", "dof_damping", "dof_armature", "dof_invweight0")
    one = jax.jit(lambda v: mismatch.apply(world, v, BASE).plant)
    for s in range(2):
        single = one(_scenario(values, s))
        for name in names + ("body_inertia", "body_iquat", "body_invweight0"):
            np.testing.assert_allclose(np.asarray(getattr(batch.mjx_model, name))[s],
                                       getattr(single.mjx_model, name), atol=1e-15, err_msg=name)
        ref = robot.load_mjmodel(_true_robot(_scenario(values, s)), people=people)
        for name in names:
            np.testing.assert_allclose(np.asarray(getattr(single.mjx_model, name)), getattr(ref, name), rtol=1e-10,
                                       atol=1e-14, err_msg=f"{name}, scenario {s}")
        np.testing.assert_allclose(np.asarray(single.mjx_model.body_invweight0)[2:9], ref.body_invweight0[2:9],
                                   rtol=1e-10, err_msg="links' body_invweight0")
        np.testing.assert_array_equal(np.asarray(single.mjx_model.body_invweight0)[10:], ref.body_invweight0[10:])


def test_sensing_delay_needs_t_erg():
    with pytest.raises(TypeError, match="pass t_erg="):
        mismatch.apply(_world(plant.jax_plant(BASE, jnp.float64)), {"sensing_delay": 0.01}, BASE)


# --- control latency in a rollout, against a MuJoCo C loop --------------------------------

def test_control_latency_rollout_matches_mujoco_loop():
    """A 0.05 s rollout with control_latency = 1 (and a drawn payload, friction) against a
    MuJoCo C loop of PD+g (g of the controller's model, MuJoCo's qfrc_bias at zero velocity)
    that applies each step's command one step late (the holding torque at q0 first)."""
    target = "[0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75]"
    cfg = config.load(EXP1, ["scenario.duration=0.05", f"scenario.references=[{{time=0.0,q={target}}}]"])
    ex = config.build(cfg, backend="jax")
    true = robot.RobotConfig(payload_mass=3.1, payload_com=(0.0, 0.01, 0.04), friction_scale=1.2)
    values = {"payload_mass": 3.1, "payload_com_x": 0.0, "payload_com_y": 0.01, "payload_com_z": 0.04,
              "friction_scale": 1.2, "control_latency": 1.0}
    base_true = settings.robot_config(cfg.plant["robot"])
    world = mismatch.apply(ex.world, values, base_true)
    assert int(world.control_latency) == 1
    rec = jax.jit(lambda p: simulate.rollout(p, world, jax.random.key(0), ex.shape))(ex.params)
    q_rec, q_v = np.asarray(rec.q), np.asarray(rec.q_v)

    kp, kd = np.asarray(ex.params.kp), np.asarray(ex.params.kd)
    controller = robot.load_mjmodel(settings.robot_config(cfg.robot))
    scratch = mujoco.MjData(controller)

    def mujoco_loop(lag: int):
        m = robot.load_mjmodel(true)
        d = mujoco.MjData(m)
        d.qpos[:] = ex.config.scenario["q0"]
        prev = gravity(controller, scratch, d.qpos)  # the holding torque at q0
        qs = []
        for j in range(ex.shape.n_updates * ex.shape.substeps):
            if j % ex.shape.substeps == 0:
                qs.append(d.qpos.copy())
            cmd = kp * (q_v[j // ex.shape.substeps] - d.qpos) - kd * d.qvel + gravity(controller, scratch, d.qpos)
            d.ctrl[:] = prev if lag else cmd
            prev = cmd
            d.qfrc_applied[:] = gaz_friction_np(d.qvel, true.friction_scale)
            mujoco.mj_step(m, d)
        return np.array(qs)

    ref = mujoco_loop(lag=1)
    err = np.abs(q_rec - ref).max()
    assert err < 1e-9, f"max |q_rollout − q_mujoco| at the updates = {err:.3g} rad"
    assert np.abs(q_rec[-1] - q_rec[0]).max() > 1e-3, "the arm must move"
    assert np.abs(mujoco_loop(lag=0) - q_rec).max() > 1e-7, "the latency must make a difference"
