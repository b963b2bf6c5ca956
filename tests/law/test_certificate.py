"""The certified terminal set (law/certificate.py): every level's sublevel set satisfies
the constraint it certifies, checked on its boundary by brute force; the sampled
model constants bound an independent, denser search; the discrete-update safeguards.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.errors import ErgJaxWarning
from erg_jax.law import certificate, dsm, dynamics, governor, robot
from erg_jax.law.params import Obstacles
from erg_jax.law.predict import predict
from paths import REPO

CONFIGS = REPO / "configs"
ALL = "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','sphere','cylinder','energy']"


@pytest.fixture(scope="module")
def law():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ErgJaxWarning)
        # certified_all: every class has a level (certified leaves the speeds to the prediction)
        cfg = config.load(CONFIGS / "exp1.toml", ["erg.terminal='certified_all'", ALL,
                                                  "erg.link_radii=[0.06,0.06,0.06,0.06,0.06,0.06,0.06]"])
    ex = config.build(cfg, backend="jax")
    return ex.params, ex.shape.structure


def _obstacles(pts: np.ndarray, rng, radii=0.06) -> Obstacles:
    """A wall, a sphere and a capsule 2 to 20 cm from the arm at its held pose (redrawn
    until the brute-force clearance is at least 2 cm)."""
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    off = (pts @ n).max() + radii + rng.uniform(0.02, 0.2)
    rr = np.full(7, radii)
    while True:
        k = rng.integers(2, 8)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        c = pts[k] + d * (radii + 0.05 + rng.uniform(0.02, 0.2))
        s = pts[k - 1] + d * 0.35
        e = s + np.array([0.0, 0.0, 0.3])
        if (_segment_clearance(pts, rr, lambda x: np.linalg.norm(x - c, axis=1) - 0.05) > 0.02
                and _segment_clearance(pts, rr, lambda x: _point_capsule(x, s, e, 0.04)) > 0.02):
            break
    f = lambda v, shape: jnp.asarray(np.asarray(v, np.float64).reshape(shape))  # noqa: E731
    return Obstacles(wall_normal=f(n, (1, 3)), wall_offset=f([off], (1,)), sphere_center=f(c, (1, 3)),
                     sphere_radius=f([0.05], (1,)), capsule_start=f(s, (1, 3)), capsule_end=f(e, (1, 3)),
                     capsule_radius=f([0.04], (1,)))


def _segment_clearance(pts, radii, dist_to_point):
    """Brute force: the smallest surface distance of the link capsules, 200 points per link."""
    lam = np.linspace(0.0, 1.0, 200)[:, None]
    out = np.inf
    for i in range(7):
        seg = (1 - lam) * pts[i] + lam * pts[i + 1]
        out = min(out, dist_to_point(seg).min() - radii[i])
    return out


def _point_capsule(x, a, b, r):
    ab = b - a
    t = np.clip(((x - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[:, None] * ab), axis=1) - r


def _split(trial: int, rng):
    """(e's direction, q̇'s (or v's) direction, e's share of the level) of boundary state ``trial``:
    all of it in one joint's position (trials 0-6) or speed (7-13), else random."""
    if trial < 14:
        j, in_pos = trial % 7, trial < 7
        return np.eye(7)[j] * in_pos, np.eye(7)[j] * (not in_pos), float(in_pos)
    return rng.normal(size=7), rng.normal(size=7), rng.uniform()


def _class_margin(name, params, obs, q, qd, e, mass, grav, pts, jac):
    """Brute force: how far the state (q, q̇) is inside class ``name``'s constraint (< 0: violated)."""
    kp, kd, radii = np.asarray(params.kp), np.asarray(params.kd), np.asarray(params.link_radii)
    if name == "joint":
        return min((q - np.asarray(params.q_min)).min(), (np.asarray(params.q_max) - q).min())
    if name == "joint_speed":
        return (np.asarray(params.qd_max) - np.abs(qd)).min()
    if name == "ee_speed":
        tw = jac @ qd
        return min(float(params.v_max) - np.linalg.norm(tw[:3]), float(params.w_max) - np.linalg.norm(tw[3:]))
    if name == "torque":
        tau = kp * e - kd * qd + grav
        return (np.asarray(params.tau_max) - np.abs(tau)).min()
    if name == "wall":
        pr = np.concatenate([radii[:1], np.maximum(radii[:-1], radii[1:]), radii[-1:]])
        n, d = np.asarray(obs.wall_normal)[0], float(obs.wall_offset[0])
        return (d - pts @ n - pr).min()
    if name == "sphere":
        c, r = np.asarray(obs.sphere_center)[0], float(obs.sphere_radius[0])
        return _segment_clearance(pts, radii, lambda x: np.linalg.norm(x - c, axis=1) - r)
    a, b = np.asarray(obs.capsule_start)[0], np.asarray(obs.capsule_end)[0]
    return _segment_clearance(pts, radii, lambda x: _point_capsule(x, a, b, float(obs.capsule_radius[0])))


def _state_terms(params):
    @jax.jit
    def terms(q):
        kin = dynamics.kinematics(params.model, q)
        return (dynamics.mass_matrix(params.model, q), dynamics.gravity(params.model, q), kin.points,
                dynamics.ee_jacobian(params.model, q, kin))

    return lambda q: tuple(np.asarray(x) for x in terms(jnp.asarray(q)))


def test_boundary_states_of_every_level_satisfy_their_constraint(law):
    """Random q_v and obstacles; states with V exactly at each class's level, energy
    split at random between e and q̇ (and all of it in one joint, the extreme cases):
    the class's constraint holds at every one (brute-force constraint evaluation)."""
    params, structure = law
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(params.q_min) + 0.15, np.asarray(params.q_max) - 0.15
    kp = np.asarray(params.kp)
    lv_fn = jax.jit(lambda qv, obs: certificate.levels(params, structure, qv, obs))
    state_terms = _state_terms(params)
    checked = {name: 0 for name in certificate.CLASSES}
    for _ in range(6):
        q_v = rng.uniform(lo, hi)
        pts_v = np.asarray(dynamics.points(params.model, jnp.asarray(q_v)))
        obs = _obstacles(pts_v, rng)
        levels = dict(zip(certificate.LEVELS, np.asarray(lv_fn(jnp.asarray(q_v), obs))))
        assert levels["invariance"] == np.inf  # V's set is invariant at every level
        for name in certificate.CLASSES:
            gamma = levels[name]
            assert 0.0 < gamma < np.inf, (name, gamma)
            for trial in range(40):
                de, dv, lam = _split(trial, rng)
                e = de * np.sqrt(2 * lam * gamma / max(de @ (kp * de), 1e-300))
                q = q_v - e
                mass, grav, pts, jac = state_terms(q)
                qd = dv * np.sqrt(2 * (1 - lam) * gamma / max(dv @ mass @ dv, 1e-300))
                v = 0.5 * qd @ mass @ qd + 0.5 * e @ (kp * e)
                np.testing.assert_allclose(v, gamma, rtol=1e-9)
                margin = _class_margin(name, params, obs, q, qd, e, mass, grav, pts, jac)
                assert margin >= -1e-9, f"{name}: level {gamma:.4g} J, state with V = level violates by {-margin:.3g}"
                checked[name] += 1
    assert all(n == 240 for n in checked.values()), checked


def test_sampled_constants_bound_a_denser_independent_search(law):
    """sup (M⁻¹)_ii, sup |∂g_i/∂q_j| (finite differences here), sup λ_max(J M⁻¹ Jᵀ) over
    8,000 other configurations and a gradient ascent from the worst: all below the
    stored constants (sampled suprema x SAFETY); the reach bounds every axis-point distance."""
    params, _ = law
    cert = params.certificate
    model = params.model
    rng = np.random.default_rng(123)
    qs = jnp.asarray(rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(8000, 7)))

    def terms(q):
        minv = jnp.linalg.inv(dynamics.mass_matrix(model, q))
        jac = dynamics.ee_jacobian(model, q)
        a = jac @ minv @ jac.T
        h = 1e-6
        fd = jnp.stack([(dynamics.gravity(model, q + h * jnp.eye(7)[j]) - dynamics.gravity(model, q - h * jnp.eye(7)[j]))
                        / (2 * h) for j in range(7)], axis=1)
        kin = dynamics.kinematics(model, q)
        lever = kin.points[None, :, :] - kin.origin[:, None, :]  # (7 axes, 8 points, 3)
        along = jnp.sum(lever * kin.axes[:, None, :], -1, keepdims=True) * kin.axes[:, None, :]
        return (jnp.diag(minv), jnp.abs(fd), jnp.stack([jnp.linalg.eigvalsh(a[:3, :3])[-1],
                                                       jnp.linalg.eigvalsh(a[3:, 3:])[-1]]),
                jnp.linalg.norm(lever - along, axis=-1))

    # blocks of 500, each fetched before the next: 2,000 configurations' batched 7x7 inverses in one
    # call wait forever on jaxlib 0.10.2's CPU runtime here (measured; 512 do not)
    fn = jax.jit(jax.vmap(terms))
    parts = [[np.asarray(x) for x in fn(qs[i:i + 500])] for i in range(0, qs.shape[0], 500)]
    minv, dg, ee, dist = (np.concatenate(xs) for xs in zip(*parts))
    worst = np.asarray(minv).max(0)
    # gradient ascent on each diagonal entry from its worst sample, inside the box
    for i in range(7):
        q = qs[int(np.argmax(np.asarray(minv)[:, i]))]
        f = jax.jit(jax.value_and_grad(lambda x: jnp.linalg.inv(dynamics.mass_matrix(model, x))[i, i]))
        for _ in range(30):
            val, g = f(q)
            worst[i] = max(worst[i], float(val))
            q = jnp.clip(q + 0.02 * g / (jnp.linalg.norm(g) + 1e-12), robot.Q_MIN, robot.Q_MAX)
    assert (worst <= np.asarray(cert.minv)).all(), (worst, np.asarray(cert.minv))
    assert (np.asarray(dg).max(0) <= np.asarray(cert.dgrav) + 1e-7).all()  # 1e-7: the differences' rounding
    assert (np.asarray(ee).max(0) <= np.asarray(cert.ee_gain)).all()
    # not vacuous: the stored suprema are within SAFETY of what is found here
    assert (np.asarray(cert.minv) <= certificate.SAFETY * worst * 1.05).all()
    reach = np.asarray(cert.reach)
    moved = np.tril(np.ones((8, 7)), k=-1).T > 0  # (7 axes, 8 points): joint j moves point k > j
    found = np.asarray(dist).max(0)
    assert (found[moved] <= reach[moved] + 1e-12).all()
    assert (reach[~moved] == 0).all()
    assert (reach[moved] <= 1.5 * found[moved] + 1e-9).all(), "the triangle bound is within 50 % of the search"


def test_step_check_keeps_the_raw_margin_of_the_applied_reference_non_negative(law):
    """At rest with q_v a few cm ahead (the certified energy term near its level) and a far
    reference: without the check a full step carries the new q_v's raw margin below 0
    (measured: lead 0.05 rad, −13.5); with it, the step is halved or held, and the new
    q_v's raw margin (recomputed) is ≥ 0."""
    import dataclasses

    params, structure = law
    structure = dataclasses.replace(structure, dsm=("torque", "joint", "energy"))
    q0 = jnp.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    obs = Obstacles(*(jnp.zeros(s) for s in ((0, 3), (0,), (0, 3), (0,), (0, 3), (0, 3), (0,))))
    checked = dataclasses.replace(structure, step_check=True)
    upd = jax.jit(governor.update, static_argnums=1)
    raw_of = jax.jit(lambda qv: dsm.margin(params, structure, q0, jnp.zeros(7), qv, obs).raw)
    q_r = q0 + jnp.asarray([0.7, 1.0, 0.05, -0.1, -0.07, 1.1, 0.0])
    found = 0
    for lead in (0.02, 0.05, 0.07):  # q_v already ahead of the arm: the energy term binds
        q_v = q0 + lead * (q_r - q0) / jnp.linalg.norm(q_r - q0)
        free = upd(params, structure, q0, jnp.zeros(7), q_v, q_r, obs)
        safe = upd(params, checked, q0, jnp.zeros(7), q_v, q_r, obs)
        raw_free, raw_safe = float(raw_of(free.q_v)), float(raw_of(safe.q_v))
        assert raw_safe >= 0.0, (lead, raw_safe, float(safe.step))
        assert float(safe.step) in governor.STEP_FRACTIONS + (0.0,)
        if raw_free < 0 <= float(free.margin.raw):
            found += 1
            assert float(safe.step) < 1.0
            np.testing.assert_allclose(np.asarray(safe.q_v), np.asarray(q_v + safe.step * (free.q_v - q_v)), atol=1e-15)
    assert found >= 1, "the case must overshoot without the check"
    # a state the prediction cannot integrate (NaN speed: Δ is not finite) holds q_v, with and without the check
    bad_qd = jnp.full(7, jnp.nan)
    for s in (structure, checked):
        held = upd(params, s, q0, bad_qd, q_v, q_r, obs)
        assert not np.isfinite(float(held.margin.delta))
        np.testing.assert_array_equal(np.asarray(held.q_v), np.asarray(q_v))


def test_sample_margin_covers_what_happens_between_prediction_samples(law):
    """The prediction sampled at dt_pred with the slack subtracted is no larger than the
    same closed loop's margins sampled 10x finer (the finer samples are the truth here)."""
    import dataclasses

    params, structure = law
    obs_free = Obstacles(*(jnp.zeros(s) for s in ((0, 3), (0,), (0, 3), (0,), (0, 3), (0, 3), (0,))))
    rng = np.random.default_rng(3)
    q = jnp.asarray([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    pts = np.asarray(dynamics.points(params.model, q))
    obs = _obstacles(pts, rng)
    obs = dataclasses.replace(obs, sphere_radius=obs_free.sphere_radius, sphere_center=obs_free.sphere_center,
                              capsule_start=obs_free.capsule_start, capsule_end=obs_free.capsule_end,
                              capsule_radius=obs_free.capsule_radius)
    st = dataclasses.replace(structure, dsm=("torque", "joint", "joint_speed", "ee_speed", "wall"), n_pred=50)
    coarse = dataclasses.replace(st, sample_margin=True)
    fine_p = dataclasses.replace(params, dt_pred=params.dt_pred / 10)
    fine = dataclasses.replace(st, n_pred=500)
    run = jax.jit(lambda p, s, qd, qv: predict(p, s, q, qd, qv, obs)[0], static_argnums=1)
    bigger = 0
    for _ in range(4):
        qd = jnp.asarray(rng.normal(size=7) * 0.8)
        q_v = q + jnp.asarray(rng.normal(size=7) * 0.3)
        tight = np.asarray(run(params, coarse, qd, q_v))
        plain = np.asarray(run(params, st, qd, q_v))
        truth = np.asarray(run(fine_p, fine, qd, q_v))
        assert (tight <= plain + 1e-12).all()
        # the 2 ms prediction's own error against the 0.2 ms one is part of what the slack must cover
        assert (tight <= truth + 1e-9).all(), dict(tight=tight, truth=truth, plain=plain)
        bigger += int((plain > truth + 1e-9).any())
    assert bigger >= 1, "the plain samples must miss a dip somewhere (else this test checks nothing)"


def test_certified_without_the_step_check_warns_with_the_ratio_and_the_fixes():
    with pytest.warns(ErgJaxWarning, match=r"update_dt·kappa_tau·max\(pd.kp\) = 0.001·9·120 = 1.08 > 1.*"
                                           r"step_check = true, or kappa_tau <= 8.333"):
        config.load(CONFIGS / "exp1.toml", ["erg.terminal='certified'"])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ErgJaxWarning)
        config.load(CONFIGS / "exp1.toml", ["erg.terminal='certified'", "erg.step_check=true"])
        config.load(CONFIGS / "exp1.toml", ["erg.terminal='certified'", "erg.kappa_tau=8.0"])
        config.load(CONFIGS / "exp1.toml")  # the paper's setting claims no certificate: no warning


def test_damping_for_level_holds_the_torque_level_and_is_the_largest_that_does(law):
    """K_D lowered to hold a torque level γ at every q_v of a set: brute-force torques of states
    with V = γ (random splits of the energy, and all of it in one joint) stay within τ_max at
    each q_v; 1 % more damping on a joint it lowered drops that joint's level below γ."""
    import dataclasses

    params, _ = law
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(params.q_min) + 0.15, np.asarray(params.q_max) - 0.15
    q_vs = rng.uniform(lo, hi, size=(12, 7))
    kp, kd0 = np.asarray(params.kp), np.asarray(params.kd)
    torque_levels = jax.jit(jax.vmap(certificate.torque_levels, in_axes=(None, 0)))
    mass_grav = jax.jit(lambda q: (dynamics.mass_matrix(params.model, q), dynamics.gravity(params.model, q)))
    for gamma in (0.2, 0.3):
        kd = certificate.damping_for_level(params, q_vs, gamma)
        assert np.all(kd <= kd0) and np.any(kd < kd0), (gamma, kd)
        lowered = dataclasses.replace(params, kd=jnp.asarray(kd))
        lv = np.asarray(torque_levels(lowered, jnp.asarray(q_vs))).min(axis=0)
        assert np.all(lv >= gamma * (1 - 1e-9)), (gamma, lv)
        for j in np.flatnonzero((kd < kd0) & (kd > 0)):
            more = dataclasses.replace(params, kd=jnp.asarray(kd).at[j].multiply(1.01))
            assert np.asarray(torque_levels(more, jnp.asarray(q_vs)))[:, j].min() < gamma, (gamma, j)
        for q_v in q_vs[:3]:
            for trial in range(30):
                de, dv, lam = _split(trial, rng)
                e = de * np.sqrt(2 * lam * gamma / max(de @ (kp * de), 1e-300))
                mass, grav = (np.asarray(x) for x in mass_grav(jnp.asarray(q_v - e)))
                qd = dv * np.sqrt(2 * (1 - lam) * gamma / max(dv @ mass @ dv, 1e-300))
                for sign in (1.0, -1.0):  # the damping's torque with and against the stiffness's
                    tau = kp * e - kd * (sign * qd) + grav
                    assert np.all(np.abs(tau) <= np.asarray(params.tau_max) + 1e-9), (gamma, q_v, tau)
    with pytest.raises(ValueError, match="gamma = 0.0: the level must be a positive number of joules"):
        certificate.damping_for_level(params, q_vs, 0.0)


#: the wrist tilt that studies.tilt_variants measures (0.3 of the torque strip's slope K_P,i/K_D,i on joints 5–7)
TILT = [0.0, 0.0, 0.0, 0.0, 7.5, 6.75, 4.5]


@pytest.fixture(scope="module")
def tilted():
    """The ``law`` fixture's config with the tilted set W = V − eᵀ diag(TILT) M q̇."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ErgJaxWarning)
        cfg = config.load(CONFIGS / "exp1.toml", ["erg.terminal='certified_all'", ALL, f"erg.tilt={TILT}",
                                                  "erg.link_radii=[0.06,0.06,0.06,0.06,0.06,0.06,0.06]"])
    ex = config.build(cfg, backend="jax")
    assert ex.shape.structure.tilted
    from erg_jax.app import studies

    assert f"erg.tilt={TILT!r}" in studies.tilt_variants()["certified + step check, horizon 0.2 s, tilted"]
    return ex.params, ex.shape.structure


def _w(params, q_v, q, qd, mass):
    """W = ½ q̇ᵀM q̇ + ½ eᵀK_P e − eᵀ diag(tilt) M q̇, e = q_v − q, written out here."""
    e = q_v - q
    return 0.5 * qd @ mass @ qd + 0.5 * e @ (np.asarray(params.kp) * e) - (np.asarray(params.tilt) * e) @ (mass @ qd)


def _w_state(params, mass_of, q_v, de, dv, lam, gamma):
    """(q, q̇) with W exactly ``gamma``: e along ``de`` with ½ eᵀ(K_P − E M(q) E) e = lam·gamma
    (bisection on its length), the rest in v = q̇ − E e along ``dv``."""
    kp, eps = np.asarray(params.kp), np.asarray(params.tilt)

    def pos(s):  # ½ eᵀ(K_P − E M(q) E) e at e = s·de
        e = s * de
        return 0.5 * e @ (kp * e) - 0.5 * (eps * e) @ mass_of(q_v - e) @ (eps * e)

    if lam > 0:
        lo, hi = 0.0, np.sqrt(2 * lam * gamma / ((1 - float(params.certificate.theta)) * (de @ (kp * de))))
        for _ in range(34):  # to 2⁻³⁴ of the length: W within ~1e-10 of gamma
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if pos(mid) < lam * gamma else (lo, mid)
        e = hi * de
    else:
        e = np.zeros(7)
    q = q_v - e
    mass = mass_of(q)
    rest = gamma - pos(hi) if lam > 0 else gamma
    v = dv * np.sqrt(2 * max(rest, 0.0) / max(dv @ mass @ dv, 1e-300)) if dv.any() else np.zeros(7)
    return q, v + eps * e, e


def test_boundary_states_of_every_tilted_level_satisfy_their_constraint(tilted):
    """The tilted set's levels (W's geometry): random q_v and obstacles, states with W exactly
    at each class's level, W's energy split at random between e and v = q̇ − E e, all of it in
    one joint's e (moving at q̇ = E e: along the torque strip) or one joint's v: the class's
    constraint holds at every one (brute force); W itself is certificate.terminal_function's."""
    params, structure = tilted
    rng = np.random.default_rng(11)
    lo, hi = np.asarray(params.q_min) + 0.15, np.asarray(params.q_max) - 0.15
    lv_fn = jax.jit(lambda qv, obs: certificate.levels(params, structure, qv, obs))
    w_fn = jax.jit(lambda qv, q, qd, m: certificate.terminal_function(params, qv, q, qd, m, True))
    state_terms = _state_terms(params)
    mass_of = lambda q: state_terms(q)[0]  # noqa: E731
    checked = {name: 0 for name in certificate.CLASSES}
    for _ in range(4):
        q_v = rng.uniform(lo, hi)
        obs = _obstacles(np.asarray(dynamics.points(params.model, jnp.asarray(q_v))), rng)
        levels = dict(zip(certificate.LEVELS, np.asarray(lv_fn(jnp.asarray(q_v), obs))))
        assert 0.0 < levels["invariance"] < np.inf
        for name in certificate.CLASSES:
            gamma = levels[name]
            assert 0.0 < gamma < np.inf, (name, gamma)
            for trial in range(24):
                de, dv, lam = _split(trial, rng)
                q, qd, e = _w_state(params, mass_of, q_v, de, dv, lam, gamma)
                mass, grav, pts, jac = state_terms(q)
                np.testing.assert_allclose(_w(params, q_v, q, qd, mass), gamma, rtol=1e-7)
                np.testing.assert_allclose(float(w_fn(jnp.asarray(q_v), jnp.asarray(q), jnp.asarray(qd),
                                                      jnp.asarray(mass))), gamma, rtol=1e-7)
                margin = _class_margin(name, params, obs, q, qd, e, mass, grav, pts, jac)
                assert margin >= -1e-9, f"{name}: level {gamma:.4g} J, state with W = level violates by {-margin:.3g}"
                checked[name] += 1
    assert all(n == 96 for n in checked.values()), checked


def test_tilted_set_derivative_is_non_positive_and_its_constants_bound_a_denser_search(tilted):
    """Ẇ along the closed loop (q̇, q̈ = M⁻¹(K_P e − K_D q̇ − C q̇), the PD + exact gravity loop with
    q_v held), by forward-mode autodiff of W, is ≤ 0 at states on W's boundary at the certified
    level Γ(q_v) and at the invariance level c_inv (random splits and single joints); θ and the
    derivative condition hold at 4,000 other configurations; and the same Ẇ goes positive
    where the tilt is too large for the damping (so the check can fail)."""
    params, structure = tilted
    kp, kd, eps = np.asarray(params.kp), np.asarray(params.kd), np.asarray(params.tilt)
    theta, c_inv = float(params.certificate.theta), float(params.certificate.inv_level)
    model = params.model

    def w_dot(p, q_v, q, qd):
        def w(q_, qd_):
            mass = dynamics.mass_matrix(model, q_)
            e = q_v - q_
            return 0.5 * qd_ @ mass @ qd_ + 0.5 * jnp.sum(p.kp * e * e) - jnp.sum(p.tilt * e * (mass @ qd_))
        mass, cq, _, _ = dynamics.dynamics_terms(model, q, qd)
        qdd = jnp.linalg.solve(mass, p.kp * (q_v - q) - p.kd * qd - cq)
        return jax.jvp(w, (q, qd), (qd, qdd))[1]

    wd = jax.jit(w_dot)
    lv_fn = jax.jit(lambda qv, obs: certificate.level(params, structure, qv, obs))
    mass_of = jax.jit(lambda q: dynamics.mass_matrix(model, q))
    mass_np = lambda q: np.asarray(mass_of(jnp.asarray(q)))  # noqa: E731
    rng = np.random.default_rng(5)
    lo, hi = np.asarray(params.q_min) + 0.15, np.asarray(params.q_max) - 0.15
    worst, n = -np.inf, 0
    for _ in range(4):
        q_v = rng.uniform(lo, hi)
        obs = _obstacles(np.asarray(dynamics.points(model, jnp.asarray(q_v))), rng)
        for gamma in (float(lv_fn(jnp.asarray(q_v), obs)), c_inv):
            for trial in range(24):
                de, dv, lam = _split(trial, rng)
                q, qd, _ = _w_state(params, mass_np, q_v, de, dv, lam, gamma)
                if ((q < robot.Q_MIN) | (q > robot.Q_MAX)).any():
                    continue  # the constants hold over the joint box; Γ(q_v) keeps the set inside it
                worst = max(worst, float(wd(params, jnp.asarray(q_v), jnp.asarray(q), jnp.asarray(qd))))
                n += 1
    assert n >= 150, n
    assert worst <= 1e-9, f"Ẇ = {worst:.3g} J/s > 0 inside the certified tilted set"
    # θ and the derivative condition at other configurations (exact eigenvalues, no SAFETY)
    qs = np.random.default_rng(321).uniform(robot.Q_MIN, robot.Q_MAX, size=(4000, 7))
    both = jax.jit(jax.vmap(lambda q: (dynamics.mass_matrix(model, q),
                                       jnp.moveaxis(jax.jacfwd(lambda x: dynamics.mass_matrix(model, x))(q), -1, 0))))
    mass, dmass = (np.concatenate(xs) for xs in zip(*[[np.asarray(x) for x in both(jnp.asarray(qs[i:i + 500]))]
                                                      for i in range(0, 4000, 500)]))
    sc = eps / np.sqrt(kp)
    found = np.linalg.eigvalsh(sc[None, :, None] * mass * sc[None, None, :])[:, -1].max()
    assert found <= theta and theta <= certificate.SAFETY * found * 1.05, (found, theta)
    dm = 1 / np.sqrt(kd * (1 - eps * kd / (4 * kp)))
    p0 = dm[None, :, None] * 0.5 * (eps[None, :, None] + eps[None, None, :]) * mass * dm[None, None, :]
    ebar = np.sqrt(2 * c_inv / ((1 - theta) * kp))
    on = np.flatnonzero(eps > 0)
    for signs in np.array(np.meshgrid(*[[-1.0, 1.0]] * len(on))).reshape(len(on), -1).T:
        s = np.zeros(7)
        s[on] = signs
        p1 = dm[None, :, None] * 0.5 * np.einsum("j,sjik->sik", s * eps * ebar, dmass) * dm[None, None, :]
        assert np.linalg.eigvalsh(p0 + p1)[:, -1].max() <= 1.0
    # a tilt the damping cannot pay for: at e = 0, Ẇ = −q̇ᵀ(K_D − sym(E M))q̇, positive along the worst direction
    import dataclasses

    big = dataclasses.replace(params, tilt=jnp.asarray(3.0 * eps))
    k = int(np.argmax(np.linalg.eigvalsh(3.0 * p0)[:, -1]))
    _, vecs = np.linalg.eigh(3.0 * p0[k] - np.eye(7))
    q_v = qs[k]
    assert float(wd(big, jnp.asarray(q_v), jnp.asarray(q_v), jnp.asarray(dm * vecs[:, -1]))) > 0


def test_a_tilt_that_is_no_certificate_is_refused_before_compiling(tilted):
    """Named errors: a tilt with the paper's terminal, one past 4 K_P/K_D, one that breaks W's
    positivity or Ẇ ≤ 0 for these gains; a knob over pd.kd of a tilted law."""
    from erg_jax.batch import evaluate
    from erg_jax.errors import ConfigError, ErgJaxError

    with pytest.raises(ConfigError, match=r"erg.tilt = .*tilts the certified terminal set only"):
        config.load(CONFIGS / "exp1.toml", [f"erg.tilt={TILT}"])
    cert = ["erg.terminal='certified'", "erg.step_check=true"]
    with pytest.raises(ConfigError, match=r"erg.tilt = .*tilt\[5\] must be < 4·pd.kp\[5\]/pd.kd\[5\] = 90 1/s"):
        config.build(config.load(CONFIGS / "exp1.toml", [*cert, "erg.tilt=[0,0,0,0,0,95,0]"]), backend="jax")
    with pytest.raises(ConfigError, match=r"erg.tilt = .*(not positive definite|Ẇ ≤ 0 fails even at e = 0)"):
        config.build(config.load(CONFIGS / "exp1.toml", [*cert, "erg.tilt=[0,0,0,0,25,22.5,15]"]), backend="jax")
    with pytest.raises(ConfigError, match=r"erg.tilt = .*Ẇ ≤ 0 fails even at e = 0.*lower the tilt or raise pd.kd"):
        config.build(config.load(CONFIGS / "exp1.toml", [*cert, "erg.tilt=[2,0,0,0,0,0,0]"]), backend="jax")
    params, _ = tilted
    with pytest.raises(ErgJaxError, match=r"knob 'kd\[5\]': the tilted terminal set"):
        evaluate.stack_params(params, {"kd[5]": np.array([1.5, 2.0])})
    evaluate.stack_params(params, {"kappa_e": np.array([7.0, 8.0])})  # other knobs are fine
