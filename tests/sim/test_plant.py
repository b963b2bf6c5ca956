"""Both plant backends against MuJoCo C's mj_step over 1 s of PD+g closed loop."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from erg_jax.law import governor, robot
from erg_jax.sim import plant
from erg_jax.law.settings import default_params

from mj_reference import pd_closed_loop
from paths import REPO

# q_v schedule at 100 Hz: two steps that saturate J6 for a while (τ demand > 12 N·m)
Q_TARGET = np.array([0.72, 0.21, 0.05, -2.47, -0.07, 2.69, 0.75])
N_STEPS = 1000  # 1 s at 1 kHz
SUBSTEPS = 10


def _schedule():
    qv = np.repeat(robot.Q0[None], N_STEPS // SUBSTEPS, axis=0)
    qv[10:] = robot.Q0 + 0.35 * (Q_TARGET - robot.Q0)
    qv[50:] = Q_TARGET
    return qv


CASES = {
    "nominal": robot.RobotConfig(),
    "armature_damping_friction": robot.RobotConfig(
        payload_mass=1.2,
        payload_com=(0.0, 0.01, 0.03),
        armature=(0.1, 0.1, 0.05, 0.05, 0.02, 0.02, 0.01),
        damping=(0.5, 0.5, 0.4, 0.4, 0.2, 0.2, 0.1),
        friction_scale=1.0,
    ),
}


def _drive(the_plant, params, qv_schedule):
    # plant and params are closed over: flattening an mjx.Model on every call
    # of a jitted function costs ~1 s on a CPU, stepping it ~10 ms
    step_fn = jax.jit(lambda state, q_v: _step(the_plant, params, state, q_v))
    # committed to the device as step_fn's outputs are: a state of uncommitted leaves (eager
    # ops' results) is another input sharding to jit, and its first call would compile twice
    state = jax.device_put(the_plant.init(jnp.asarray(robot.Q0)), jax.devices()[0])
    qs = [np.asarray(state.q)]
    saturated = False
    for k in range(N_STEPS):
        q_v = jnp.asarray(qv_schedule[k // SUBSTEPS])
        state, tau_app, tau_cmd = step_fn(state, q_v)
        saturated |= bool(np.any(np.abs(np.asarray(tau_cmd)) > robot.TAU_MAX))
        qs.append(np.asarray(state.q))
    return np.array(qs), saturated


def _step(the_plant, params, state, q_v):
    tau = governor.pd_torque(params, state.q, state.qd, q_v)
    nxt, tau_app, _ = the_plant.step(state, tau)
    return nxt, tau_app, tau


@pytest.mark.parametrize("case", sorted(CASES))
def test_jax_plant_matches_mj_step(case):
    cfg = CASES[case]
    params = default_params(cfg, jnp.float64)
    sched = _schedule()
    ref = pd_closed_loop(
        robot.load_mjmodel(cfg), robot.Q0, sched, np.asarray(params.kp), np.asarray(params.kd), N_STEPS,
        friction_scale=cfg.friction_scale, substeps=SUBSTEPS,
    )
    ours, saturated = _drive(plant.jax_plant(cfg, jnp.float64), params, sched)
    assert saturated, "the test must exercise actuator saturation"
    err = np.abs(ours - ref).max()
    assert err < 1e-6, f"max |q_jax − q_mujoco| over 1 s = {err:.3g} rad"
    assert np.abs(ref[-1] - ref[0]).max() > 0.5, "the arm must actually move"


def test_mjx_plant_matches_mj_step():
    """MJX: one jitted mjx.step driven from Python (a scan over mjx.step is far
    too slow to compile on a CPU), float64, 1 s of closed loop."""
    cfg = CASES["armature_damping_friction"]
    params = default_params(cfg, jnp.float64)
    sched = _schedule()
    ref = pd_closed_loop(
        robot.load_mjmodel(cfg), robot.Q0, sched, np.asarray(params.kp), np.asarray(params.kd), N_STEPS,
        friction_scale=cfg.friction_scale, substeps=SUBSTEPS,
    )
    the_plant = plant.mjx_plant(cfg, jnp.float64)
    assert the_plant.init(jnp.asarray(robot.Q0)).data.qpos.dtype == jnp.float64
    ours, saturated = _drive(the_plant, params, sched)
    assert saturated
    err = np.abs(ours - ref).max()
    assert err < 1e-6, f"max |q_mjx − q_mujoco| over 1 s = {err:.3g} rad"


def test_mjx_rollout_equals_jax_rollout():
    """A whole closed-loop rollout (ERG + PD+g + plant, 1.5 s) on the MJX plant
    equals the same rollout on the JAX plant."""
    import pathlib

    from erg_jax import config
    from erg_jax.sim import rollout as simulate

    cfg = config.load(
        REPO / "configs" / "exp1.toml",
        ["scenario.duration=1.5", "scenario.references=[{time=0.5,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]"],
    )
    recs = {}
    for backend in ("jax", "mjx"):
        ex = config.build(cfg, backend=backend)
        sc = ex.world  # closed over: see _drive
        recs[backend] = jax.jit(lambda p, sc=sc, ex=ex: simulate.rollout(p, sc, jax.random.key(0), ex.shape))(ex.params)
    dq = np.abs(np.asarray(recs["mjx"].q) - np.asarray(recs["jax"].q)).max()
    assert dq < 1e-9, f"max |q_mjx − q_jax| = {dq:.3g} rad"
    assert np.abs(np.asarray(recs["jax"].q[-1]) - robot.Q0).max() > 0.3
