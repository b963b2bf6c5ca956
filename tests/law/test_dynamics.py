"""The controller's internal model against MuJoCo C and finite differences."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from erg_jax.errors import InputError
from erg_jax.law import dynamics, robot

from mj_reference import full_mass, separate_payload_model

CONFIGS = {
    "paper_point_payload": robot.RobotConfig(),
    "bare_arm": robot.RobotConfig(payload_mass=0.0),
    "payload_with_inertia_and_armature": robot.RobotConfig(
        payload_mass=1.7,
        payload_com=(0.01, -0.02, 0.04),
        payload_inertia=(0.012, 0.018, 0.009, 0.001, -0.002, 0.0015),
        armature=(0.1, 0.05, 0.1, 0.05, 0.02, 0.02, 0.01),
    ),
}


def _random_states(rng, n):
    q = rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(n, 7))
    qd = rng.normal(scale=1.5, size=(n, 7))
    return q, qd


def _mj_model(cfg):
    # Payloads with inertia: MuJoCo combines the separate body itself.
    if cfg.payload_mass > 0 and any(cfg.payload_inertia):
        return separate_payload_model(cfg)
    return robot.load_mjmodel(cfg)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_mass_bias_gravity_match_mujoco_float64(name):
    cfg = CONFIGS[name]
    m = _mj_model(cfg)
    d = mujoco.MjData(m)
    model = dynamics.arm_model(cfg, jnp.float64)
    terms = jax.jit(dynamics.dynamics_terms)
    rng = np.random.default_rng(0)
    for q, qd in zip(*_random_states(rng, 20)):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        mass, cor, grav, kin = terms(model, jnp.asarray(q), jnp.asarray(qd))
        ref_m = full_mass(m, d)
        np.testing.assert_allclose(mass, ref_m, rtol=0, atol=1e-9 * np.abs(ref_m).max(), err_msg="M(q)")
        np.testing.assert_allclose(
            cor + grav, d.qfrc_bias, rtol=0, atol=1e-9 * np.abs(d.qfrc_bias).max(), err_msg="C q̇ + g"
        )
        d2 = mujoco.MjData(m)
        d2.qpos[:] = q
        mujoco.mj_forward(m, d2)
        np.testing.assert_allclose(grav, d2.qfrc_bias, rtol=0, atol=1e-9 * np.abs(d2.qfrc_bias).max(), err_msg="g")
        # joint points = origins of bodies link1..link7, flange = the site
        link_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i + 1}") for i in range(7)]
        np.testing.assert_allclose(kin.origin, d.xpos[link_ids], atol=1e-12, err_msg="joint points")
        np.testing.assert_allclose(kin.rot, d.xmat[link_ids].reshape(7, 3, 3), atol=1e-12, err_msg="link frames")
        np.testing.assert_allclose(kin.flange, d.site_xpos[0], atol=1e-12, err_msg="flange")


def test_sanity_figures_from_facts():
    """Reference figures of the published model (Franka's DH table, Gaz et al.'s inertials): g(q0)
    with and without the 2.5 kg point payload, the flange at q0 and M(q0)'s diagonal."""
    q0 = jnp.asarray(robot.Q0)
    bare = dynamics.arm_model(robot.RobotConfig(payload_mass=0.0), jnp.float64)
    loaded = dynamics.arm_model(robot.RobotConfig(), jnp.float64)
    np.testing.assert_allclose(
        dynamics.gravity(bare, q0), [0, -1.771, -0.644, 18.574, 0.634, 1.694, 0], atol=1e-3
    )
    np.testing.assert_allclose(
        dynamics.gravity(loaded, q0), [0, -9.298, -0.644, 30.149, 0.634, 3.852, 0], atol=1e-3
    )
    np.testing.assert_allclose(dynamics.points(bare, q0)[-1], [0.307, 0.0, 0.590], atol=1e-3)
    np.testing.assert_allclose(
        np.diag(dynamics.mass_matrix(bare, q0)), [0.461, 1.445, 0.879, 0.789, 0.028, 0.033, 0.005], atol=1e-3
    )


def test_jacobians_match_finite_differences_and_mujoco():
    cfg = robot.RobotConfig()
    model = dynamics.arm_model(cfg, jnp.float64)
    m = robot.load_mjmodel(cfg)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    eps = 1e-6
    for q in rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(5, 7)):
        qj = jnp.asarray(q)
        jac = dynamics.point_jacobians(model, qj)  # (8, 3, 7)
        fd = np.stack(
            [
                (np.asarray(dynamics.points(model, qj.at[j].add(eps))) - np.asarray(dynamics.points(model, qj.at[j].add(-eps))))
                / (2 * eps)
                for j in range(7)
            ],
            axis=-1,
        )
        np.testing.assert_allclose(jac, fd, atol=1e-8, err_msg="point Jacobians vs central differences")
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jacp, jacr, 0)
        ee = dynamics.ee_jacobian(model, qj)
        np.testing.assert_allclose(ee[:3], jacp, atol=1e-12, err_msg="flange linear Jacobian")
        np.testing.assert_allclose(ee[3:], jacr, atol=1e-12, err_msg="flange angular Jacobian")
        # padding (errata 9): J_i has no column for joints that do not move p_i
        for i in range(7):
            assert np.all(np.asarray(jac[i][:, i:]) == 0.0), f"J_{i + 1} must be zero from column {i + 1} on"


def test_float32_agrees_with_float64():
    cfg = robot.RobotConfig()
    m64 = dynamics.arm_model(cfg, jnp.float64)
    m32 = dynamics.arm_model(cfg, jnp.float32)
    rng = np.random.default_rng(2)
    for q, qd in zip(*_random_states(rng, 5)):
        a = dynamics.dynamics_terms(m64, jnp.asarray(q), jnp.asarray(qd))
        b = dynamics.dynamics_terms(m32, jnp.asarray(q, jnp.float32), jnp.asarray(qd, jnp.float32))
        assert b[0].dtype == jnp.float32
        for x, y, name in zip(a[:3], b[:3], ("M", "C q̇", "g")):
            np.testing.assert_allclose(y, x, atol=2e-5 * float(np.abs(x).max()) + 1e-6, err_msg=name)


def test_kinematics_vmapped_over_time_keeps_its_points_and_axes():
    """A Kinematics from vmap (leading time axis) gives the same points and axes as
    each sample alone (viz draws recordings from the vmapped one)."""
    model = dynamics.arm_model(robot.RobotConfig(), jnp.float64)
    qs = jnp.asarray(np.random.default_rng(5).uniform(robot.Q_MIN, robot.Q_MAX, (4, 7)))
    kin = jax.vmap(dynamics.kinematics, in_axes=(None, 0))(model, qs)
    assert kin.points.shape == (4, 8, 3) and kin.axes.shape == (4, 7, 3)
    for t in range(4):
        one = dynamics.kinematics(model, qs[t])
        np.testing.assert_array_equal(kin.points[t], one.points)
        np.testing.assert_array_equal(kin.axes[t], one.axes)


def test_spd_solve_matches_lapack_on_mass_matrices_and_random_spd():
    """The unrolled Cholesky solve against numpy's LAPACK solve: the arm's mass matrices
    (with and without the plant's implicit damping term) and random SPD matrices of
    condition up to 1e8; a non-positive-definite matrix gives NaN, not a wrong answer."""
    rng = np.random.default_rng(3)
    model = dynamics.arm_model(dtype=jnp.float64)
    qs = rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(64, 7))
    mats = [np.asarray(dynamics.mass_matrix(model, jnp.asarray(q))) for q in qs[:32]]
    mats += [m + np.diag(rng.uniform(0, 0.01, 7)) for m in mats[:8]]
    for c in np.logspace(0, 8, 24):
        u, _ = np.linalg.qr(rng.normal(size=(7, 7)))
        mats.append(u @ np.diag(np.geomspace(1.0, 1.0 / c, 7)) @ u.T)
    a = np.stack(mats)
    b = rng.normal(size=(len(a), 7)) * 10.0
    cholesky = functools.partial(dynamics.spd_solve, solver="cholesky")
    x = np.asarray(jax.jit(jax.vmap(cholesky))(jnp.asarray(a), jnp.asarray(b)))
    bad = np.diag([1.0, 1.0, -1.0, 1.0, 1.0, 1.0, 1.0])
    assert np.isnan(np.asarray(cholesky(jnp.asarray(bad), jnp.ones(7)))).any()
    ref = np.linalg.solve(a, b[..., None])[..., 0]
    cond = np.linalg.cond(a)
    err = np.linalg.norm(x - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert np.all(err <= 1e-13 * cond + 1e-14), (err / cond).max()
    lu = functools.partial(dynamics.spd_solve, solver="lu")
    x_lu = np.asarray(jax.jit(jax.vmap(lu))(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(x_lu, ref, rtol=1e-6)
    assert dynamics.resolved_solver("cholesky") == "cholesky" and dynamics.resolved_solver("lu") == "lu"
    assert dynamics.resolved_solver() == ("lu" if jax.default_backend() == "cpu" else "cholesky")  # "auto"
    with pytest.raises(InputError, match=r"^solver = 'qr': must be one of \['auto', 'cholesky', 'lu'\]$"):
        dynamics.spd_solve(jnp.eye(7), jnp.ones(7), "qr")


def test_the_solvers_give_the_same_prediction_and_plant_steps_in_float64():
    """The solvers side by side (equal to 1e-9 in float64): a 100-step prediction of the PD+g
    loop (dsm) and 200 steps of the JAX plant, each solver a static argument."""
    from erg_jax.law import dsm, settings
    from erg_jax.sim import plant as plant_lib

    params, _ = settings.law(settings.defaults(), jnp.float64)
    q0 = jnp.asarray([0.1, -0.6, 0.2, -2.2, 0.1, 1.7, 0.6])
    q_v = q0 + jnp.asarray([0.3, 0.2, -0.2, 0.3, 0.2, -0.2, 0.3])
    pl = plant_lib.jax_plant(dtype=jnp.float64)

    def plant_run(q, solver):
        def body(st, _):
            tau = params.kp * (q_v - st.q) - params.kd * st.qd + dynamics.gravity(params.model, st.q)
            return pl.step(st, tau, None, solver)[0], st.q
        return jax.lax.scan(body, pl.init(q), None, length=200)[1]

    out = {}
    for name in ("lu", "cholesky"):
        pred = jax.jit(lambda q, qd: dsm.predicted_trajectory(params, 100, q, qd, q_v, name))(q0, 0.1 * q0)
        out[name] = (*pred, jax.jit(plant_run, static_argnums=1)(q0, name))
    for a, b in zip(out["lu"], out["cholesky"]):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-9)
