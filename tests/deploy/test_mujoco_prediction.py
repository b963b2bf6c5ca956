"""The controller's prediction through MuJoCo C (``Controller(prediction="mujoco")``)
against the law's JAX prediction: the samples of one prediction, and the applied
reference of every update over a drive with a moving person, in float64 (1e-9)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.deploy.controller import Controller
from erg_jax.deploy.mujoco_prediction import MujocoPrediction
from erg_jax.errors import InputError
from erg_jax.law import dsm, dynamics, robot
from erg_jax.law.predict.array import closed_loop
from erg_jax.law import settings as settings_lib
from erg_jax.sim import rollout as simulate
from paths import REPO as ROOT

Q0 = np.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def _jax_window(params, n, q, qd, q_v):
    """The law's own samples: its integrator (dsm.predicted_trajectory), kinematics and
    closed-loop acceleration (the array form's closed_loop), evaluated sample by sample."""
    qs, qds, taus = dsm.predicted_trajectory(params, n, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(q_v))
    kin = jax.vmap(lambda x: dynamics.kinematics(params.model, x))(qs)
    twist = jax.vmap(lambda x, v, k: dynamics.ee_jacobian(params.model, x, k) @ v)(qs, qds, kin)
    qdd = jax.vmap(lambda x, v: closed_loop(params, x, v, jnp.asarray(q_v))[1])(qs, qds)
    return dict(q=qs, qd=qds, tau=taus, qdd=qdd.at[-1].set(0.0), points=kin.points, twist=twist)


@pytest.mark.parametrize("robot_section", [
    {},  # the paper's 2.5 kg payload
    {"payload_mass": 1.0, "payload_com": [0.01, -0.02, 0.05], "payload_inertia": [0.002, 0.003, 0.001, 0.0, 0.0, 0.0],
     "armature": [0.1, 0.1, 0.1, 0.08, 0.05, 0.05, 0.05]},
])
def test_samples_equal_the_jax_prediction(robot_section):
    jax.config.update("jax_enable_x64", True)
    overrides = [f"robot.{k}={v!r}" for k, v in robot_section.items()]
    settings = config.load(ROOT / "configs" / "exp6.toml", overrides).controller
    params, structure = settings_lib.law(settings, jnp.float64)
    n = structure.n_pred
    pred = MujocoPrediction(settings_lib.robot_config(settings.robot), params.kp, params.kd, float(params.dt_pred), n,
                            max_rollouts=2)
    rng = np.random.default_rng(3)
    q = Q0 + 0.3 * rng.standard_normal(7)
    qd = 0.5 * rng.standard_normal(7)
    q_vs = q + 0.3 * rng.standard_normal((2, 7))
    states, sensors = pred.rollout(q, qd, q_vs)
    assert states.shape == (2, n, 14) and sensors.shape == (2, n + 1, 37)
    for r in range(2):
        ours = pred.window(q, qd, states[r], sensors[r])
        want = _jax_window(params, n, q, qd, q_vs[r])
        assert np.abs(np.asarray(want["q"]) - q).max() > 0.05, "the arm must move over the horizon"
        for name, tol in (("q", 1e-11), ("qd", 1e-10), ("tau", 1e-9), ("qdd", 1e-7), ("points", 1e-11), ("twist", 1e-10)):
            np.testing.assert_allclose(np.asarray(getattr(ours, name)), np.asarray(want[name]), rtol=0, atol=tol,
                                       err_msg=f"rollout {r}: {name}")


@pytest.mark.parametrize("overrides", [
    ["erg.obstacle_motion='velocity'"],
    ["erg.step_check=true", "erg.sample_margin=true", "erg.terminal='certified'"],
])
def test_every_update_equals_the_jax_prediction(overrides):
    """Both controllers see the same measured states (a plant driven by the JAX one) for
    2 s of Exp 5 with the person walking in; each MuJoCo update is compared, then its
    q_v set to the JAX one's so that rounding cannot accumulate."""
    cfg = config.load(ROOT / "configs" / "exp5.toml", ["scenario.duration=2.0", "human.peak_speed=1.0"] + overrides)
    ex = config.build(cfg, backend="jax")
    ref_ctl, mj_ctl = Controller(cfg.controller), Controller(cfg.controller, prediction="mujoco")
    plant, setup = ex.world.plant, ex.shape
    step = jax.jit(lambda st, tau, obs: plant.step(st, jnp.asarray(tau), obs)[0])
    state = plant.init(ex.world.q0)
    for c in (ref_ctl, mj_ctl):
        c.reset(np.asarray(ex.world.q0))
    worst, moved = 0.0, 0.0
    for k in range(setup.n_updates):
        obs = jax.tree.map(lambda x: x[k], ex.world.obstacles) if setup.moving_obstacles else ex.world.obstacles
        ref = np.asarray(simulate.reference_at(ex.world, k))
        q, qd = np.asarray(state.q), np.asarray(state.qd)
        before = ref_ctl.q_v.copy()
        want = ref_ctl.update(q, qd, ref, obs)
        ours = mj_ctl.update(q, qd, ref, obs)
        worst = max(worst, float(np.abs(ours - want).max()))
        moved = max(moved, float(np.abs(want - before).max()))
        mj_ctl.q_v, mj_ctl._q_v_np = want.copy(), np.asarray(want, np.float64)
        for _ in range(setup.substeps):
            state = step(state, ref_ctl.torque(np.asarray(state.q), np.asarray(state.qd)), obs)
    assert moved > 1e-4, "the reference must move"
    assert worst < 1e-9, f"max |q_v mujoco − q_v jax| over {setup.n_updates} updates = {worst:.3g} rad"


def test_bad_prediction_arguments_are_named():
    settings = config.load(ROOT / "configs" / "exp6.toml").controller
    with pytest.raises(InputError, match=r"Controller\(prediction\).*'cuda'.*allowed: jax, mujoco"):
        Controller(settings, prediction="cuda")
    with pytest.raises(InputError, match=r"Controller\(dtype\).*float32.*computes in float64"):
        Controller(settings, dtype="float32", prediction="mujoco")
    with pytest.raises(robot.ErgJaxError, match="kp and kd must have shape"):
        robot.prediction_mjmodel(robot.RobotConfig(), np.ones(6), np.ones(7), 0.002)
