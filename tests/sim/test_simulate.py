"""Closed-loop rollouts: batch equals loop, the paper's Exp 1–3, static safety beyond them."""

import contextlib
import functools
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.errors import ErgJaxWarning
from erg_jax.law import dynamics
from erg_jax.sim import metrics, rollout as simulate
from problems import long_jit
from paths import REPO
from running_reference import check_record

CONFIGS = REPO / "configs"


#: The paper judges its robot as line segments through the joint points (c·p_i ≤ d, eqs. 38-40):
#: its published behaviour is reproduced with that geometry, not the physical capsules.
PAPER_GEOMETRY = ("plant.robot.link_radii=[0,0,0,0,0,0,0]",)


@functools.lru_cache(maxsize=None)
def _run(name: str, overrides: tuple = PAPER_GEOMETRY):
    cfg = config.load(CONFIGS / f"{name}.toml", list(overrides))
    ex = config.build(cfg, backend="jax")
    rec = long_jit(simulate.rollout, static_argnums=3)(ex.params, ex.world, jax.random.key(0), ex.shape)
    m = metrics.to_json(metrics.summarize(rec, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg))
    return ex, rec, m


VIOLATION_KEYS = [k for k in simulate.VIOLATIONS]


def _wall_at_1khz(ex, rec, wall: int = 0) -> np.ndarray:
    """Reference, MuJoCo C: the closed loop replayed at the plant rate (PD+g on MuJoCo's own
    dynamics, q_v held over each ERG period as the record says it was applied, the plant's
    friction), and the signed distance of the true robot's link capsules to ``wall`` at the state
    of every plant step (link origins and the flange from MuJoCo's kinematics; a point's radius the
    larger of its two links'): (T · substeps,) m. Checked to replay the rollout's q at the updates."""
    import mujoco

    from erg_jax.law import robot, settings
    from mj_reference import pd_closed_loop

    rc = settings.robot_config(ex.config.plant["robot"])
    m = robot.load_mjmodel(rc, ex.config.plant["dt"])
    sub = ex.shape.substeps
    q_v = np.asarray(rec.q_v)
    qs = pd_closed_loop(m, np.asarray(ex.world.q0), q_v, np.asarray(ex.config.pd["kp"]), np.asarray(ex.config.pd["kd"]),
                        q_v.shape[0] * sub, friction_scale=rc.friction_scale, substeps=sub)[:-1]
    np.testing.assert_allclose(qs[::sub], np.asarray(rec.q), rtol=0, atol=1e-8, err_msg="the replay's q at the updates")
    d = mujoco.MjData(m)
    bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(1, 8)]
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    pts = []
    for q in qs:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        pts.append(np.concatenate([d.xpos[bodies], d.site_xpos[[flange]]]))
    radii = np.asarray(ex.world.plant.link_radii)
    point_r = np.concatenate([radii[:1], np.maximum(radii[:-1], radii[1:]), radii[-1:]])
    c, off = np.asarray(ex.world.obstacles.wall_normal[wall]), float(ex.world.obstacles.wall_offset[wall])
    return np.min(off - np.asarray(pts) @ c - point_r[None], axis=1)


def _running_equals_summarize(name: str) -> None:
    """The metrics as running reductions (what the batch evaluator computes) equal summarize of
    this experiment's record (tests/running_reference.py)."""
    ex, rec, _ = _run(name)
    check_record(rec, ex.ref_start, tolerance=ex.config.metrics["target_tolerance"], t_erg=ex.t_erg,
                 threshold=ex.shape.moving_threshold, where=name)


@pytest.mark.paper
def test_exp1_reaches_every_reference_safely():
    _, rec, m = _run("exp1")
    assert m["final_error"] < 0.01, m
    assert len(m["time_to_target"]) == 3 and all(t is not None for t in m["time_to_target"]), m
    assert m["min_dsm"] > 0.0, "the unclipped DSM stays positive: no predicted violation (paper Fig. 4)"
    for k in VIOLATION_KEYS:
        assert m[k] <= 1e-6, (k, m[k])
    assert not m["nonfinite"]
    _running_equals_summarize("exp1")  # three steps, each settled


@pytest.mark.paper
def test_exp2_without_wall_dsm_transient_overshoots_the_applied_reference():
    """Paper: without the wall DSM the wall is crossed by almost 2 cm. This
    simulation (nominal model, no sensing delay) does not cross the paper's
    wall: the closest approach is ~5.6 cm at t ≈ 4.2 s while q_v itself stays
    ~13 cm away (docs/paper.md, Exp 2). What the paper's point rests on does hold:
    the arm's transient overshoots q_v towards the wall by several cm, which
    nothing in the navigation field accounts for. The closest approach is MuJoCo C's
    replay at 1 kHz (to 1e-9 m: a minimum of the update instants alone is 3.4 µm off)."""
    ex, rec, m = _run("exp2")
    wall = np.asarray(rec.wall_dist[:, 0])
    c, d = ex.world.obstacles.wall_normal[0], ex.world.obstacles.wall_offset[0]
    wall_qv = np.asarray(jax.vmap(lambda qv: jnp.min(d - dynamics.points(ex.params.model, qv) @ c))(rec.q_v))
    assert wall.min() < wall_qv.min() - 0.05, (wall.min(), wall_qv.min())
    # the closest approach as MuJoCo C replays it at 1 kHz: ~5.6 cm at t ≈ 4.2 s, no crossing
    ref = _wall_at_1khz(ex, rec)
    t_min = np.argmin(ref) * ex.config.plant["dt"]
    assert 0.05 < ref.min() < 0.06 and 4.0 < t_min < 4.4, (ref.min(), t_min)
    np.testing.assert_allclose(m["min_wall_distance"], ref.min(), rtol=0, atol=1e-9, err_msg="min_wall_distance")
    assert m["violation_wall"] == 0.0


@pytest.mark.paper
def test_exp3_with_wall_dsm_never_crosses_and_settles_short_of_the_reference():
    _, rec, m = _run("exp3")
    assert m["violation_wall"] == 0.0, m
    assert m["final_reference_gap"] > 0.05, m
    assert m["time_to_target"][0] is not None and m["time_to_target"][1] is None
    for k in ("violation_torque", "violation_joint", "violation_joint_speed"):
        assert m[k] <= 1e-6, (k, m[k])
    _running_equals_summarize("exp3")  # a wall; a step that never settles


def test_the_true_geometry_judges_and_does_not_act():
    """Exp 3 with the physical link capsules (the default): the same trajectory as with the
    paper's points (the JAX plant has no contact, the controller assumes 0 either way), but
    the distances are the capsules' (brute force here), so the thick arm is found inside the
    wall the point-robot never crosses. Its 1 kHz minimum against MuJoCo C's replay of every
    plant step, which dips 20 µm below the 100 Hz rows: fails on a minimum of the update
    instants alone (``wall_min=wall_j[0]`` in rollout.rollout), which the 100 Hz rows'
    ``min <= their minimum`` check could not see."""
    ex0, rec0, m0 = _run("exp3")
    ex, rec, m = _run("exp3", ())
    np.testing.assert_array_equal(np.asarray(rec.q), np.asarray(rec0.q))
    radii = np.asarray(ex.world.plant.link_radii)
    assert radii.min() > 0.05
    point_r = np.concatenate([radii[:1], np.maximum(radii[:-1], radii[1:]), radii[-1:]])
    c, d = np.asarray(ex.world.obstacles.wall_normal[0]), float(ex.world.obstacles.wall_offset[0])
    pts = np.asarray(jax.vmap(lambda q: dynamics.points(ex.world.plant.arm, q))(rec.q))  # (T, 8, 3)
    want = np.min(d - pts @ c - point_r[None], axis=1)
    np.testing.assert_allclose(np.asarray(rec.wall_dist[:, 0]), want, atol=1e-12)
    assert m0["violation_wall"] == 0.0 and m["violation_wall"] > 0.01, (m0["violation_wall"], m["violation_wall"])
    # the 1 kHz minimum against MuJoCo C's replay at every plant step (the record's 100 Hz rows are a tenth of them)
    ref = _wall_at_1khz(ex, rec)
    np.testing.assert_allclose(m["min_wall_distance"], ref.min(), rtol=0, atol=1e-9, err_msg="min_wall_distance")
    assert m["violation_wall"] == pytest.approx(-ref.min(), abs=1e-9)
    assert ref.min() < want.min() - 1e-5, "the 1 kHz minimum falls between two updates here (by 20 µm)"


def test_vmapped_parameter_batch_equals_loop_of_single_rollouts():
    cfg = config.load(
        CONFIGS / "exp3.toml",
        ["scenario.duration=1.2", "scenario.references=[{time=0.1,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]"],
    )
    ex = config.build(cfg, backend="jax")
    kappas = jnp.asarray([3.0, 9.0, 20.0])
    kds = jnp.asarray([6.0, 8.0, 10.0])
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), ex.params)
    batch = batch.__class__(**{**vars(batch), "kappa_tau": kappas, "kd": batch.kd.at[:, 0].set(kds)})
    in_axes = jax.tree.map(lambda _: 0, batch)
    fn = jax.jit(jax.vmap(simulate.rollout, in_axes=(in_axes, None, None, None)), static_argnums=3)
    batched = fn(batch, ex.world, jax.random.key(0), ex.shape)
    single = jax.jit(simulate.rollout, static_argnums=3)
    for i in range(3):
        p = jax.tree.map(lambda x: x[i], batch)
        one = single(p, ex.world, jax.random.key(0), ex.shape)
        for field in ("q", "q_v", "delta", "dsm_terms", "violation", "tau_cmd"):
            a, b = np.asarray(getattr(batched, field))[i], np.asarray(getattr(one, field))
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10, err_msg=f"{field} of set {i}")
    q_end = np.asarray(batched.q[:, -1])
    assert np.abs(q_end[0] - q_end[2]).max() > 1e-3, "different parameters must give different rollouts"


#: The paper's settings are not safe on these scenarios, measured: with its horizon (100 x 2 ms) and
#: E_term = 12 J, scenario 9 of the 12 crosses its wall by 5.28 mm at t = 2.73 s: q_v is held 20 cm
#: from the wall from t = 2.50 s (Delta = 0), but the arm's transient already carries it 20 cm towards
#: the wall. The 0.2 s prediction sees the crossing too late and the terminal set V <= 12 J is not
#: inside the wall constraint. The same scenarios with the certified terminal set: no violation
#: (measured also: a 0.4 s horizon, E_term = 3 J). (scenario: {class: m}, to 0.1 mm)
PAPER_SETTINGS_VIOLATE = {9: {"violation_wall": 5.28e-3}}


@pytest.mark.parametrize(
    "overrides,violations",
    [
        pytest.param((), PAPER_SETTINGS_VIOLATE, id="paper"),
        # the certified terminal set (law/certificate.py) is inside every guarded constraint (with the
        # paper's h·κ^τ·K_P = 1.08 and no step check: the step check's cost is measured by the falsifier)
        pytest.param(("erg.terminal='certified'",), {}, id="certified"),
    ],
)
def test_static_safety_random_references_and_walls(overrides, violations):
    """Seeded random joint references and walls, every constraint class on: the violations of the
    plant's trajectory (vmapped over scenarios) are exactly those measured, none with the
    certified terminal set, the paper's one wall crossing with its (PAPER_SETTINGS_VIOLATE). Was a
    strict xfail of "no violation" for the paper's settings, which any exception (a crash, a
    typo in an override) passed as the expected failure, and any failed precondition too."""
    n = 12
    rng = np.random.default_rng(2026)
    # certified without the step check is this case's point (the step check's cost is the falsifier's): the
    # config check says so, and this asserts it does rather than printing it at the suite's end
    said = (pytest.warns(ErgJaxWarning, match="step_check") if "erg.terminal='certified'" in overrides
            else contextlib.nullcontext())
    with said:
        cfg = config.load(
            CONFIGS / "exp3.toml",
            [
                "scenario.duration=4.0",
                "scenario.references=[{time=0.2,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]",
                "erg.dsm=['torque','joint','joint_speed','ee_speed','wall','energy']",
                *PAPER_GEOMETRY,  # the paper's guarantee is for its point robot
                *overrides,
            ],
        )
    ex = config.build(cfg, backend="jax")
    lo, hi = np.asarray(ex.params.q_min), np.asarray(ex.params.q_max)
    q0 = np.asarray(ex.world.q0)
    pts0 = np.asarray(dynamics.points(ex.params.model, jnp.asarray(q0)))
    refs, normals, offsets = [], [], []
    for _ in range(n):
        refs.append(rng.uniform(lo + 0.05, hi - 0.05))
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(-0.4, 0.4)
        nrm = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        normals.append(nrm)
        offsets.append(float((pts0 @ nrm).max() + rng.uniform(0.05, 0.3)))
    sc = ex.world
    obs = sc.obstacles.__class__(**{**vars(sc.obstacles),
                                    "wall_normal": jnp.asarray(normals)[:, None, :],
                                    "wall_offset": jnp.asarray(offsets)[:, None]})
    batch = sc.__class__(q0=sc.q0, ref_q=jnp.asarray(refs)[:, None, :], ref_start=sc.ref_start, obstacles=obs, plant=sc.plant)
    axes = sc.__class__(q0=None, ref_q=0, ref_start=None,
                        obstacles=obs.__class__(**{k: (0 if k.startswith("wall") else None) for k in vars(obs)}),
                        plant=None, sensing_noise=None, sensing_delay=None, control_latency=None)
    fn = long_jit(jax.vmap(simulate.rollout, in_axes=(None, axes, None, None)), static_argnums=3)
    rec = fn(ex.params, batch, jax.random.key(0), ex.shape)
    worst = np.asarray(rec.violation).max(axis=1)  # (n, 7)
    moved = np.abs(np.asarray(rec.q[:, -1]) - q0).max(axis=1)
    assert (moved > 0.05).sum() >= n // 2, "most references must make the arm move"
    bad = {int(i): {simulate.VIOLATIONS[j]: float(worst[i, j]) for j in range(7) if worst[i, j] > 1e-6}
           for i in range(n) if worst[i].max() > 1e-6}
    assert {i: set(v) for i, v in bad.items()} == {i: set(v) for i, v in violations.items()}, \
        f"violations over {n} random scenarios: {bad}"
    for i, v in violations.items():
        for k, depth in v.items():
            assert bad[i][k] == pytest.approx(depth, abs=1e-4), (i, k, bad[i][k])
    assert not bool(np.asarray(rec.nonfinite).any())


@pytest.mark.paper
def test_exp5_slow_approach_no_contact_robot_yields_and_returns():
    """Paper Exp 5 (Sec. 5.5.1): the person's arm approaches at 0.3 m/s; the robot
    moves away, never touches it, and goes back to q0 once the arm retreats."""
    ex, rec, m = _run("exp5")
    human_dist = np.minimum(np.asarray(rec.sphere_dist).min(axis=1), np.asarray(rec.capsule_dist).min(axis=1))
    assert human_dist.min() > 0.0, f"contact: min distance {human_dist.min():.3f} m"
    dev = np.linalg.norm(np.asarray(rec.q) - np.asarray(ex.world.q0), axis=1)
    assert dev.max() > 0.2, "the robot must move away from the approaching arm"
    assert m["final_error"] < 0.01, "and come back to q0"
    for k in VIOLATION_KEYS:
        assert m[k] <= 1e-6, (k, m[k])


def _point_segment(p, a, b):
    """Brute force, numpy: distance (...,) from points p to segments [a, b] (broadcast over ...)."""
    ab = b - a
    ab2 = np.sum(ab * ab, -1)
    s = np.clip(np.sum((p - a) * ab, -1) / np.where(ab2 > 0.0, ab2, 1.0), 0.0, 1.0)  # a point-like link: s = 0
    return np.linalg.norm(a + s[..., None] * ab - p, axis=-1)


def _distances(arm, link_radii, qs, obstacles):
    """Brute force: signed distances (T, Ns), (T, Nc) of the arm's link capsules at qs (T, 7)
    to spheres and capsules (T, N, ...). A capsule's distance is the least over 201 points
    along each link (the distance is convex along a segment: error < 1e-5 m here)."""
    pts = np.asarray(jax.vmap(lambda q: dynamics.points(arm, q))(jnp.asarray(qs)))  # (T, 8, 3)
    a, b = pts[:, :-1, None, :], pts[:, 1:, None, :]  # (T, 7, 1, 3)
    r = np.asarray(link_radii)[None, :, None]
    c = np.asarray(obstacles.sphere_center)[:, None]  # (T, 1, Ns, 3)
    sph = (_point_segment(c, a, b) - r).min(axis=1) - np.asarray(obstacles.sphere_radius)
    lam = np.linspace(0.0, 1.0, 201)[None, None, :, None]
    along = a + lam * (b - a)  # (T, 7, 201, 3)
    cap = []
    for j in range(np.asarray(obstacles.capsule_radius).shape[1]):
        s0 = np.asarray(obstacles.capsule_start)[:, None, None, j]
        s1 = np.asarray(obstacles.capsule_end)[:, None, None, j]
        d = _point_segment(along, s0, s1).min(axis=2) - np.asarray(link_radii)[None]
        cap.append(d.min(axis=1) - np.asarray(obstacles.capsule_radius)[:, j])
    return sph, np.stack(cap, axis=1)


def test_sensing_delay_and_noise_reach_the_controller_not_the_metrics():
    """The controller sees obstacles late and noisy; the record's distances use the truth."""
    from erg_jax.sim.rollout import perceived, sensed

    _, rec0, _ = _run("exp5")
    ex, rec1, _ = _run("exp5", ("sensing.delay=0.05", "sensing.noise=0.01"))
    tracks = ex.world.obstacles
    seen = sensed(tracks, jnp.asarray(300), 5, jnp.asarray(0.0), jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(seen.capsule_end), np.asarray(tracks.capsule_end[295]))
    noisy = sensed(tracks, jnp.asarray(300), 5, jnp.asarray(0.01), jax.random.key(0))
    err = np.asarray(noisy.capsule_end - tracks.capsule_end[295])
    assert 0.003 < err.std() < 0.03 and np.all(np.asarray(noisy.capsule_radius) == np.asarray(tracks.capsule_radius[295]))
    assert not np.allclose(np.asarray(rec0.q), np.asarray(rec1.q)), "the robot reacts to what it sees"
    # the record's distances are those of the robot's q to the true track, by brute force ...
    rows = np.arange(0, ex.shape.n_updates, 4)
    at = lambda obs: jax.tree.map(lambda x: np.asarray(x)[rows], obs)  # noqa: E731
    arm, radii = ex.world.plant.arm, ex.world.plant.link_radii  # the true robot's capsules judge
    sph, cap = _distances(arm, radii, np.asarray(rec1.q)[rows], at(tracks))
    np.testing.assert_allclose(np.asarray(rec1.sphere_dist)[rows], sph, atol=1e-9, err_msg="sphere_dist: true track")
    np.testing.assert_allclose(np.asarray(rec1.capsule_dist)[rows], cap, atol=1e-4, err_msg="capsule_dist: true track")
    # ... not to the late, noisy track the controller saw
    seen_all, _ = perceived(tracks, jax.random.key(0), ex.world.sensing_noise, ex.world.sensing_delay, ex.t_erg,
                            ex.shape.n_updates)
    sph_seen, cap_seen = _distances(arm, radii, np.asarray(rec1.q)[rows], at(seen_all))
    assert np.abs(sph_seen - sph).max() > 5e-3 and np.abs(cap_seen - cap).max() > 5e-3


@pytest.mark.paper
def test_exp4_follows_the_plate_and_never_crosses_the_virtual_wall():
    ex, rec, m = _run("exp4")
    assert ex.ik_failures == 0
    # the pose reference does lie behind the wall for part of the run
    ref_flange = np.asarray(jax.vmap(lambda q: dynamics.points(ex.params.model, q)[-1])(rec.q_r))
    assert ref_flange[:, 1].max() > 0.15 + 0.05, "the reference must cross the wall"
    assert m["violation_wall"] == 0.0, m
    for k in VIOLATION_KEYS:
        assert m[k] <= 1e-6, (k, m[k])
    # where the reference is well inside the admissible side, the arm keeps up
    err = np.linalg.norm(np.asarray(rec.q_r - rec.q), axis=1)
    free = ref_flange[:, 1] < -0.1
    assert free.any() and np.median(err[free]) < 0.1


@pytest.mark.paper
def test_exp6_follows_the_plate_around_the_person():
    ex, rec, m = _run("exp6")
    assert ex.ik_failures == 0
    human_dist = np.minimum(np.asarray(rec.sphere_dist).min(1), np.asarray(rec.capsule_dist).min(1))
    assert human_dist.min() > 0.0, "no contact with the person"
    for k in VIOLATION_KEYS:
        assert m[k] <= 1e-6, (k, m[k])
    # the person costs tracking: the arm leaves the plate's path while the person is
    # within the repulsion's reach (zeta = 0.40 m), and keeps up with it otherwise
    err = np.linalg.norm(np.asarray(rec.q_r - rec.q), axis=1)
    near = human_dist < 0.40
    assert near.any() and (~near).any()
    assert err[near].max() > 0.2 and np.median(err[~near]) < 0.1, (err[near].max(), np.median(err[~near]))
    _running_equals_summarize("exp6")  # the plate: a step at every update; a person moving
