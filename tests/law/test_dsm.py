"""The DSM's prediction against MuJoCo C, and its margins against brute force on that trajectory."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from erg_jax.law import dsm, robot
from erg_jax.law.params import DSM_TERMS, Obstacles, LawStructure
from erg_jax.law.settings import default_params

from mj_reference import gravity
from scipy.optimize import minimize_scalar

CFG = robot.RobotConfig()
P = default_params(CFG, jnp.float64)
N_PRED = 100


def _mujoco_prediction(q, qd, q_v):
    """Symplectic Euler at dt_pred with PD+g, MuJoCo's own M, C q̇, g (errata 2).

    Returns q̂, q̂̇, τ̂ at samples 0..N and the flange twist per sample."""
    m = robot.load_mjmodel(CFG, timestep=float(P.dt_pred))
    m.actuator_ctrllimited[:] = 0  # the prediction does not saturate
    d, scratch = mujoco.MjData(m), mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, qd
    kp, kd = np.asarray(P.kp), np.asarray(P.kd)
    qs, qds, taus, twists, pts = [], [], [], [], []
    link_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i + 1}") for i in range(7)]
    for k in range(N_PRED + 1):
        tau = kp * (q_v - d.qpos) - kd * d.qvel + gravity(m, scratch, d.qpos)
        mujoco.mj_forward(m, d)
        jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jacp, jacr, 0)
        qs.append(d.qpos.copy())
        qds.append(d.qvel.copy())
        taus.append(tau)
        twists.append(np.concatenate([jacp @ d.qvel, jacr @ d.qvel]))
        pts.append(np.vstack([d.xpos[link_ids], d.site_xpos[0]]))
        if k < N_PRED:
            d.ctrl[:] = tau
            mujoco.mj_step(m, d)
    return tuple(np.array(x) for x in (qs, qds, taus, twists, pts))


def _point_segment(c, a, b):
    """Distance from point c (3,) to the segment a -> b (closed form: the clamped projection)."""
    ab = b - a
    s = np.clip(np.dot(c - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(a + s * ab - c))


def _segment_segment(a, b, c0, c1):
    """Distance between the segments a -> b and c0 -> c1: the least over a -> b of the distance to
    c0 -> c1, a convex function of the position along a -> b, minimised by Brent's bounded method
    to 1e-12 of the segment (no closed form shared with erg_jax.law.geometry)."""
    f = lambda s: _point_segment(a + s * (b - a), c0, c1)  # noqa: E731
    r = minimize_scalar(f, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-12})
    return min(r.fun, f(0.0), f(1.0))


def _state():
    rng = np.random.default_rng(3)
    q = robot.Q0 + rng.normal(scale=0.2, size=7)
    qd = rng.normal(scale=0.5, size=7)
    q_v = q + rng.normal(scale=0.15, size=7)
    return q, qd, q_v


def test_prediction_matches_mujoco_euler():
    q, qd, q_v = _state()
    ref_q, ref_qd, ref_tau, _, _ = _mujoco_prediction(q, qd, q_v)
    ours = jax.jit(dsm.predicted_trajectory, static_argnums=1)(P, N_PRED, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(q_v))
    np.testing.assert_allclose(ours[0], ref_q, atol=1e-9, err_msg="q̂")
    np.testing.assert_allclose(ours[1], ref_qd, atol=1e-8, err_msg="q̂̇")
    np.testing.assert_allclose(ours[2], ref_tau, atol=1e-7, err_msg="τ̂")
    assert np.abs(ref_q[-1] - ref_q[0]).max() > 0.01, "the prediction must move"


@pytest.mark.parametrize("form", ["array", "window"])
def test_margins_match_brute_force_over_the_window(form):
    """Both array forms of the prediction (margins in the scan, after it) against brute force on
    MuJoCo's trajectory: every term to 1e-6 of its value (the obstacle distances in closed form or
    by a bounded 1-d minimisation, agreeing to 1e-13 m); the other forms are compared with the
    array form in tests/law/predict/test_forms.py. Fails on a sphere distance 1 mm short
    (``- 1e-3`` in the margins' obstacle distances), which a sampled reference at 1 mm spacing,
    needing a 2 mm tolerance, passed."""
    q, qd, q_v = _state()
    ref_q, ref_qd, ref_tau, twist, pts = _mujoco_prediction(q, qd, q_v)
    flange = pts[0, -1]
    normal = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    offset = float(normal @ flange + 0.12)
    center = flange + np.array([0.0, 0.25, 0.05])
    cap = (flange + np.array([-0.2, -0.3, 0.1]), flange + np.array([0.2, -0.3, 0.1]))
    radii = np.array([0.0, 0.02, 0.03, 0.0, 0.01, 0.02, 0.04])
    params = P.__class__(**{**vars(P), "link_radii": jnp.asarray(radii)})
    obs = Obstacles(
        wall_normal=jnp.asarray([normal]),
        wall_offset=jnp.asarray([offset]),
        sphere_center=jnp.asarray([center]),
        sphere_radius=jnp.asarray([0.1]),
        capsule_start=jnp.asarray([cap[0]]),
        capsule_end=jnp.asarray([cap[1]]),
        capsule_radius=jnp.asarray([0.05]),
    )
    m = dsm.margin(params, LawStructure(n_pred=N_PRED, prediction_form=form), jnp.asarray(q), jnp.asarray(qd),
                   jnp.asarray(q_v), obs)

    # brute force on MuJoCo's trajectory; obstacle distances of every link at every sample
    tau_m = (P.tau_max[None] - np.abs(ref_tau)).min()
    q_m = min((ref_q - np.asarray(P.q_min)).min(), (np.asarray(P.q_max) - ref_q).min())
    qd_m = (np.asarray(P.qd_max)[None] - np.abs(ref_qd)).min()
    x_m = min(1.7 - np.linalg.norm(twist[:, :3], axis=1).max(), 2.5 - np.linalg.norm(twist[:, 3:], axis=1).max())
    r_pt = np.concatenate([radii[:1], np.maximum(radii[:-1], radii[1:]), radii[-1:]])
    w_m = (offset - pts @ normal - r_pt[None]).min()
    sph, cyl = np.inf, np.inf
    for k in range(N_PRED + 1):
        for i in range(7):
            sph = min(sph, _point_segment(center, pts[k, i], pts[k, i + 1]) - 0.1 - radii[i])
            cyl = min(cyl, _segment_segment(pts[k, i], pts[k, i + 1], cap[0], cap[1]) - 0.05 - radii[i])
    kp = np.asarray(P.kp)
    e = q_v - ref_q[-1]
    mm = robot.load_mjmodel(CFG)
    dd = mujoco.MjData(mm)
    dd.qpos[:] = ref_q[-1]
    mujoco.mj_forward(mm, dd)
    mass = np.zeros((7, 7))
    mujoco.mj_fullM(mm, dd, mass)
    energy = 0.5 * ref_qd[-1] @ mass @ ref_qd[-1] + 0.5 * e @ (kp * e)
    kap = [P.kappa_tau, P.kappa_q, P.kappa_qd, P.kappa_x, P.kappa_w, P.kappa_s, P.kappa_c]
    expect = [float(k) * v for k, v in zip(kap, (tau_m, q_m, qd_m, x_m, w_m, sph, cyl))]
    expect.append(float(P.kappa_e) * (float(P.e_term) - energy))
    got = np.asarray(m.terms)
    for i, name in enumerate(DSM_TERMS):
        tol = 1e-6 * abs(expect[i]) + 1e-6
        np.testing.assert_allclose(got[i], expect[i], atol=tol, err_msg=f"DSM term {name}")
    np.testing.assert_allclose(float(m.energy), energy, rtol=1e-9)
    np.testing.assert_allclose(float(m.delta), max(min(expect), 0.0), atol=1e-6, err_msg="Δ")


def test_switched_off_terms_are_inf_and_delta_is_clipped():
    q, qd, q_v = _state()
    m = dsm.margin(P, LawStructure(dsm=("torque", "energy")), jnp.asarray(q), jnp.asarray(qd), jnp.asarray(q_v), Obstacles(
        *(jnp.zeros((0, 3)), jnp.zeros((0,)), jnp.zeros((0, 3)), jnp.zeros((0,)), jnp.zeros((0, 3)), jnp.zeros((0, 3)), jnp.zeros((0,)))
    ))
    terms = np.asarray(m.terms)
    on = [DSM_TERMS.index("torque"), DSM_TERMS.index("energy")]
    assert all(np.isfinite(terms[i]) for i in on)
    assert all(np.isinf(terms[i]) and terms[i] > 0 for i in range(8) if i not in on)
    assert float(m.raw) == terms[on].min()
    # a far-away q_v makes the first predicted torque exceed its limit: Δ clips to 0
    far = dsm.margin(P, LawStructure(dsm=("torque",)), jnp.asarray(q), jnp.asarray(qd), jnp.asarray(q) + 1.0, Obstacles(
        *(jnp.zeros((0, 3)), jnp.zeros((0,)), jnp.zeros((0, 3)), jnp.zeros((0,)), jnp.zeros((0, 3)), jnp.zeros((0, 3)), jnp.zeros((0,)))
    ))
    assert float(far.raw) < 0.0 and float(far.delta) == 0.0


@pytest.mark.parametrize("form", ["array", "window"])
def test_velocity_variant_meets_moving_obstacles_where_they_will_be(form):
    """obstacle_motion = "velocity": the sphere margin is the brute-force minimum over
    the window of the distance to the sphere *moved* at its velocity; "static"
    (the paper) holds it still. To 10 nm (the closed-form reference agrees to 1e-15 m): fails
    on the sphere moved 1 ms too far (``x + (t + 0.001) · v`` where the margins move the obstacles: 1.5 mm nearer,
    which the 2 mm tolerance of a sampled reference let pass)."""
    q, qd, q_v = _state()
    ref_q, _, _, _, pts = _mujoco_prediction(q, qd, q_v)
    flange = pts[0, -1]
    center0 = flange + np.array([0.45, 0.0, 0.0])
    vel = np.array([-1.5, 0.0, 0.0])  # approaching at 1.5 m/s
    z3, z = jnp.zeros((0, 3)), jnp.zeros((0,))
    obs = Obstacles(z3, z, jnp.asarray([center0]), jnp.asarray([0.1]), z3, z3, z)
    vels = Obstacles(z3, z, jnp.asarray([vel]), jnp.asarray([0.0]), z3, z3, z)
    dt = float(P.dt_pred)

    def brute(moving):
        best = np.inf
        for k in range(N_PRED + 1):
            c = center0 + (vel * k * dt if moving else 0.0)
            for i in range(7):
                best = min(best, _point_segment(c, pts[k, i], pts[k, i + 1]) - 0.1)
        return best

    idx = DSM_TERMS.index("sphere")
    for motion, moving in (("velocity", True), ("static", False)):
        st = LawStructure(dsm=("sphere",), n_pred=N_PRED, obstacle_motion=motion, prediction_form=form)
        m = dsm.margin(P, st, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(q_v), obs, vels)
        np.testing.assert_allclose(float(m.terms[idx]) / float(P.kappa_s), brute(moving), rtol=0, atol=1e-8,
                                   err_msg=motion)
    assert brute(True) < brute(False) - 0.2, "the moving sphere comes much nearer within the horizon"
