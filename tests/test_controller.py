"""The exported setting and the single-instance controller: round trip, checks on
loading, and parity with the evaluator's rollout (q within 1e-6 rad over 10 s)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.deploy import export
from erg_jax.sim import rollout as simulate
from erg_jax.deploy.controller import Controller
from erg_jax.errors import ConfigError

ROOT = pathlib.Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def _drive(ctl: Controller, ex, pose=None):
    """Step the experiment's plant through the controller, as a robot loop would."""
    plant, setup = ex.world.plant, ex.shape
    step = jax.jit(lambda st, tau, obs: plant.step(st, jnp.asarray(tau), obs)[0])
    state = plant.init(ex.world.q0)
    ctl.reset(np.asarray(ex.world.q0))
    qs = []
    for k in range(setup.n_updates):
        qs.append(np.asarray(state.q))
        obs = jax.tree.map(lambda x: x[k], ex.world.obstacles) if setup.moving_obstacles else ex.world.obstacles
        ref = (pose[0][k], pose[1][k]) if pose is not None else np.asarray(simulate.reference_at(ex.world, k))
        ctl.update(np.asarray(state.q), np.asarray(state.qd), ref, obs)
        for _ in range(setup.substeps):
            state = step(state, ctl.torque(np.asarray(state.q), np.asarray(state.qd)), obs)
    return np.asarray(qs)


def _rollout_q(ex):
    return np.asarray(jax.jit(simulate.rollout, static_argnums=3)(ex.params, ex.world, jax.random.key(0), ex.shape).q)


@pytest.mark.parametrize("name,overrides", [
    ("exp5", ["scenario.duration=10.0", "human.peak_speed=1.0", "erg.obstacle_motion='velocity'"]),
    ("exp6", ["scenario.duration=10.0"]),
])
def test_controller_reproduces_the_rollout(tmp_path, name, overrides):
    cfg = config.load(CONFIGS / f"{name}.toml", overrides)
    ex = config.build(cfg, backend="jax")
    path = export.export(cfg, tmp_path / "tuned.toml", {"source": str(CONFIGS / f"{name}.toml"), "seed": 0})
    ctl = Controller.from_file(path)
    pose = None
    if cfg.pose_reference is not None:  # the controller gets the pose and solves IK itself
        from erg_jax.law import dynamics
        from erg_jax.sim import scenarios

        pr = cfg.pose_reference
        rot0 = dynamics.kinematics(ex.params.model, ex.world.q0).rot[-1]
        pose = scenarios.plate_track(ex.shape.n_updates, ex.t_erg, pr["center"], pr["amplitude"], pr["period"],
                                     pr["offset"], np.asarray(rot0), pr["yaw_amplitude"], pr["start"])
    ours = _drive(ctl, ex, pose)
    want = _rollout_q(ex)
    err = np.abs(ours - want).max()
    assert err < 1e-6, f"max |q_controller − q_rollout| over 10 s = {err:.3g} rad"
    assert np.abs(want - want[0]).max() > 0.1, "the arm must move"


def test_exported_file_round_trips_and_bad_files_are_named(tmp_path):
    cfg = config.load(CONFIGS / "exp6.toml", ["erg.kappa_s=321.5", "pd.kp=[100,100,100,90,40,40,10]"])
    path = export.export(cfg, tmp_path / "tuned.toml", {"tuning_problem": "x.toml", "validation": {"n": 3}})
    back = export.load(path)
    assert back.erg == cfg.erg and back.pd == cfg.pd and back.robot == cfg.robot
    text = path.read_text()
    assert 'schema = "erg_jax.tuned/1"' in text and '"erg.kappa_s" = "rad/(s·m)"' in text
    assert export.provenance_of(path)["validation"] == '{"n": 3}'

    def bad(old, new, message):
        p = tmp_path / "bad.toml"
        p.write_text(text.replace(old, new, 1))
        with pytest.raises(ConfigError, match=message):
            export.load(p)

    bad('schema = "erg_jax.tuned/1"', 'schema = "erg_jax.tuned/0"', "schema = 'erg_jax.tuned/0': must be 'erg_jax.tuned/1'")
    bad('robot_model = "franka_panda/craig-dh/gaz2019"', 'robot_model = "ur5e"', "tuned for another robot")
    bad("kappa_s = 321.5", "kappa_s = -1.0", "erg.kappa_s = -1.0: must be > 0.0")
    bad("zeta_s = 0.4", "zeta_s = 0.001", "erg.zeta_s = 0.001: must be > erg.delta_s")
    with pytest.raises(ValueError, match=r"reference: shape \(6,\), expected \(7,\)"):
        ctl = Controller(back)
        ctl.reset(np.zeros(7) - 0.5)
        ctl.update(np.zeros(7), np.zeros(7), np.zeros(6))


def test_numpy_gravity_matches_mujoco_c():
    import mujoco

    from erg_jax.law import dynamics, robot
    from erg_jax.deploy.controller import NumpyGravity

    cfg = robot.RobotConfig(payload_mass=2.5, payload_com=(0.01, 0.0, 0.05))
    g = NumpyGravity(dynamics.arm_model(cfg, jnp.float64))
    m = robot.load_mjmodel(cfg)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.uniform(robot.Q_MIN, robot.Q_MAX)
        d.qpos[:], d.qvel[:] = q, 0.0
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(g(q), d.qfrc_bias, rtol=1e-9, atol=1e-9)


def test_drive_paces_the_loop_and_logs_its_timing(tmp_path):
    from erg_jax.deploy import realtime

    cfg = config.load(CONFIGS / "exp1.toml", ["scenario.duration=1.0",
                                              "scenario.references=[{time=0.5,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]"])
    ex = config.build(cfg, backend="jax")
    out = realtime.drive(Controller(cfg), ex, 0.3, tmp_path, say=lambda *a: None)
    assert out["ticks"] == 300 and 0.29 < out["wall_s"] < 1.0
    assert (tmp_path / "timing.json").is_file() and (tmp_path / "loop.npz").is_file()
    # before the first step (t = 0.5 s) the arm holds q0
    np.testing.assert_allclose(out["final_q"], np.asarray(ex.world.q0), atol=1e-3)
