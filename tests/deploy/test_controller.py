"""The exported setting and the single-instance controller: round trip, checks on
loading, and parity with the evaluator's rollout (q within 1e-6 rad over 10 s)."""

import json
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.deploy import export
from erg_jax.sim import rollout as simulate
from erg_jax.deploy.controller import Controller
from erg_jax.errors import ConfigError, ErgJaxError, InputError, NotReadyError
from erg_jax.law import dynamics, robot
from paths import REPO as ROOT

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


#: 4 s each (the loop steps the plant from Python, 10 calls an update): Exp 5's person has come and
#: the robot yielded (Δ = 0, its whole 0.105 rad excursion of 10 s), Exp 6 has followed the plate 0.86 rad
@pytest.mark.parametrize("name,overrides", [
    ("exp5", ["scenario.duration=4.0", "human.peak_speed=1.0", "erg.obstacle_motion='velocity'"]),
    ("exp6", ["scenario.duration=4.0"]),
])
def test_controller_reproduces_the_rollout(tmp_path, name, overrides):
    cfg = config.load(CONFIGS / f"{name}.toml", overrides)
    ex = config.build(cfg, backend="jax")
    path = export.export(cfg.controller, tmp_path / "tuned.toml", {"source": str(CONFIGS / f"{name}.toml"), "seed": 0})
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
    assert err < 1e-6, f"max |q_controller − q_rollout| over 4 s = {err:.3g} rad"
    assert np.abs(want - want[0]).max() > 0.1, "the arm must move"


def test_exported_file_round_trips_and_bad_files_are_named(tmp_path):
    cfg = config.load(CONFIGS / "exp6.toml", ["erg.kappa_s=321.5", "pd.kp=[100,100,100,90,40,40,10]"])
    path = export.export(cfg.controller, tmp_path / "tuned.toml", {"tuning_problem": "x.toml", "validation": {"n": 3}})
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


def test_every_bad_input_is_a_named_error():
    """Each mistake a robot integration can make raises an ErgJaxError subclass whose
    message names the input, its value and what is allowed (checked in full)."""
    ctl = Controller(config.load(CONFIGS / "exp1.toml").controller)
    ex = re.escape
    with pytest.raises(NotReadyError, match=ex("Controller.torque before Controller.reset(q): reset with the measured "
                                               "q first")):
        ctl.torque(np.zeros(7), np.zeros(7))
    with pytest.raises(NotReadyError, match=ex("Controller.update before Controller.reset(q)")):
        ctl.update(np.zeros(7), np.zeros(7), np.zeros(7))
    with pytest.raises(InputError, match="^" + ex("q = [0.0, 0.0]: must have shape (7,) (rad), got shape (2,)") + "$"):
        ctl.reset([0.0, 0.0])
    with pytest.raises(InputError, match="^" + ex("q = [nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]: must be finite") + "$"):
        ctl.reset([np.nan] + [0.0] * 6)
    ctl.reset(np.asarray(robot.Q0))
    with pytest.raises(InputError, match="^" + ex("dq = [0.0, 0.0, 0.0]: must have shape (7,) (rad/s), got shape (3,)")):
        ctl.torque(np.zeros(7), np.zeros(3))
    with pytest.raises(InputError, match="^" + ex("reference = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]: must have shape (7,) "
                                                  "(rad, or a pose (position (3,), rotation (3, 3))), got shape (6,)")):
        ctl.update(np.zeros(7), np.zeros(7), np.zeros(6))
    with pytest.raises(InputError, match="^" + ex("reference rotation = [1.0, 0.0, 0.0]: must have shape (3, 3) "
                                                  "(rotation matrix), got shape (3,)")):
        ctl.update(np.zeros(7), np.zeros(7), (np.zeros(3), np.asarray([1.0, 0.0, 0.0])))
    with pytest.raises(InputError, match="^" + ex("obstacles['cylinders'] = []: unknown key; allowed: walls, spheres, "
                                                  "capsules") + "$"):
        ctl.update(np.zeros(7), np.zeros(7), np.zeros(7), {"cylinders": []})
    with pytest.raises(InputError, match="^" + ex("obstacles['spheres'] = [([0.5, 0.0], 0.1)]: must be a list of "
                                                  "(center (3,), radius) in m") + "$"):
        ctl.update(np.zeros(7), np.zeros(7), np.zeros(7), {"spheres": [([0.5, 0.0], 0.1)]})
    with pytest.raises(InputError, match="^" + ex("obstacles (sphere_radius) = [inf]: must be finite") + "$"):
        ctl.update(np.zeros(7), np.zeros(7), np.zeros(7), {"spheres": [([0.5, 0.0, 0.5], np.inf)]})
    with pytest.raises(InputError, match="^" + ex("Controller(dtype) = 'float16': allowed: float32, float64") + "$"):
        Controller(config.load(CONFIGS / "exp1.toml").controller, dtype="float16")
    with pytest.raises(InputError, match="^" + ex("Controller(settings) = 'Config': must be an "
                                                  "erg_jax.law.settings.ControllerSettings (a validated config's "
                                                  ".controller)") + "$"):
        Controller(config.load(CONFIGS / "exp1.toml"))
    with pytest.raises(InputError, match="^" + ex("Controller(prediction_form) = 'fused': allowed: array, window, "
                                                  "elementwise, kernel") + "$"):
        Controller(config.load(CONFIGS / "exp1.toml").controller, prediction_form="fused")
    with pytest.raises(InputError, match="^" + ex("Controller(solver) = 'qr': allowed: auto, cholesky, lu") + "$"):
        Controller(config.load(CONFIGS / "exp1.toml").controller, solver="qr")
    # still the builtin kinds a caller may already catch
    assert issubclass(InputError, ValueError) and issubclass(NotReadyError, RuntimeError)
    assert issubclass(InputError, ErgJaxError) and issubclass(NotReadyError, ErgJaxError)


@pytest.mark.parametrize("payload", [
    dict(payload_mass=2.5),
    dict(payload_mass=1.7, payload_com=(0.01, -0.02, 0.04), payload_inertia=(0.012, 0.018, 0.009, 0.001, -0.002, 0.0015)),
])
def test_torque_equals_the_laws_pd_torque(payload):
    """The 1 kHz torque (MuJoCo C's mj_rne) against the law's JAX PD+g (governor.pd_torque,
    whose g(q) is dynamics.gravity), float64, random states and applied references."""
    from erg_jax.law import governor, settings

    s = settings.validate({"robot": payload})
    ctl = Controller(s)
    params, _ = settings.law(s, jnp.float64)
    want_fn = jax.jit(lambda q, qd, qv: governor.pd_torque(params, q, qd, qv))
    rng = np.random.default_rng(3)
    for _ in range(25):
        q, q_v = rng.uniform(robot.Q_MIN, robot.Q_MAX, (2, 7))
        qd = rng.normal(scale=1.0, size=7)
        ctl.reset(q_v)
        got = ctl.torque(q, qd)
        want = np.asarray(want_fn(q, qd, q_v))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg="Controller.torque vs governor.pd_torque")
    ctl.reset(q)  # K_P (q_v − q) = 0 and q̇ = 0: the torque is g(q) alone
    g = np.asarray(jax.jit(dynamics.gravity)(params.model, jnp.asarray(q)))
    np.testing.assert_allclose(ctl.torque(q, np.zeros(7)), g, rtol=0, atol=1e-9, err_msg="g(q)")


def test_drive_runs_the_loop_and_logs_every_tick(tmp_path):
    """Structure, not speed: every tick is logged, an update every 10th, and before the
    first reference step (t = 0.5 s) the arm holds q0."""
    from erg_jax.deploy.drive import drive

    cfg = config.load(CONFIGS / "exp1.toml", ["scenario.duration=1.0",
                                              "scenario.references=[{time=0.5,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]"])
    ex = config.build(cfg, backend="jax")
    plant = ex.world.plant
    step = jax.jit(lambda st, tau, obs: plant.step(st, jnp.asarray(tau), obs)[0])
    refs = [np.asarray(simulate.reference_at(ex.world, k)) for k in range(ex.shape.n_updates)]
    out = drive(Controller(cfg.controller), step, plant.init(ex.world.q0), refs, [ex.world.obstacles],
                         cfg.plant["dt"], ex.shape.substeps, 0.3, tmp_path, say=lambda *a: None)
    assert out["ticks"] == 300 and out["updates"] == 30
    log = np.load(tmp_path / "loop.npz")
    assert log["period_s"].shape == (300,) and log["torque_s"].shape == (300,) and log["update_s"].shape == (30,)
    assert log["q"].shape == (30, 7) and np.all(log["period_s"] > 0)
    assert json.loads((tmp_path / "timing.json").read_text())["ticks"] == 300
    np.testing.assert_allclose(out["final_q"], np.asarray(ex.world.q0), atol=1e-3)
    with pytest.raises(InputError, match=re.escape("substeps = 0: must be an integer ≥ 1 (plant ticks per ERG update)")):
        drive(Controller(cfg.controller), step, plant.init(ex.world.q0), refs, [ex.world.obstacles],
                       cfg.plant["dt"], 0, 0.3)
