"""The metrics as running reductions (metrics.Running, what the batch evaluator's rollouts carry)
against summarize of the full record, float64.

Bit for bit wherever the reduction is a max, a min, a count, a flag or the last row, and for the
mean time to target (both add the steps in order); the two sums over updates
(``tracking_error_integral``, ``contact_time``), which Running adds one update at a time and
summarize leaves to XLA's reduction order, within ``SUM_RTOL``. Hand-made records reach the corner
cases (steps repeated, past the end, at every update; NaN rows; ties between first onsets); real
rollouts check that the rows the rollout folds in its scan are its record's rows (a rollout with
``running`` against the same rollout without, on a world with a wall, sampled people who touch the
arm, a moving plate reference, drawn model error and sensing delay). The paper's experiments and
the MJX plant's records are checked where their tests build them (test_simulate, test_mjx_contact,
through tests/running_reference.py).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax import config
from erg_jax.sim import metrics, rollout as simulate
from erg_jax.sim.rollout import MOVING_SCALE, Record
from paths import REPO
from running_reference import THR, T_ERG, assert_running_equals_summarize, check_record

def _random_record(rng, n: int, k: int, n_walls: int) -> Record:
    """A record of n rows whose every field summarize reads is drawn: errors either side of the
    tolerance (NaN rows among them, flagged non-finite), standstill rows, violations and signed
    margins (a class with nothing to violate: +inf throughout), walls, and contacts as the
    rollout makes them (onsets on a coarse grid of times, so that first onsets tie across
    primitives; speeds either side of the threshold; moving margins < 0 exactly at robot-moving
    onsets), contact forces of the MJX plant or the JAX plant's NaN."""
    err = np.where(rng.uniform(size=n) < rng.uniform(0.1, 0.9), 0.3, 0.01) * (0.5 + rng.uniform(size=n))
    nan_rows = rng.uniform(size=n) < (0.05 if rng.uniform() < 0.3 else 0.0)
    err[nan_rows] = np.nan
    q = np.tile(np.array([0.1, -0.2, 0.0, -1.5, 0.0, 1.2, 0.4]), (n, 1)) + 0.01 * rng.standard_normal((n, 7))
    u = rng.standard_normal((n, 7))
    q_r = q + err[:, None] * u / np.linalg.norm(u, axis=1, keepdims=True)
    q_v = q_r - 0.02 * rng.standard_normal((n, 7))
    delta = np.where(rng.uniform(size=n) < 0.2, 0.0, rng.uniform(0.0, 1.0, n))
    violation = np.where(rng.uniform(size=(n, 7)) < 0.1, rng.exponential(0.1, (n, 7)), 0.0)
    margin_scaled = rng.normal(0.3, 0.3, (n, 7))
    margin_scaled[:, rng.integers(0, 7)] = np.inf
    violation[nan_rows] = np.nan
    onsets = ((rng.uniform(size=(n, k)) < 0.15) * rng.integers(1, 3, (n, k))).astype(np.int32)  # as the rollout's
    times = (np.arange(n)[:, None] + rng.integers(0, 3, (n, k)) / 3.0) * T_ERG
    times = np.where(onsets > 0, times, np.nan)
    speed = rng.choice([-0.1, 0.0, 0.019, 0.021, 0.3], (n, k)) + 1e-4 * rng.standard_normal((n, k))
    moving = np.where(onsets > 0, MOVING_SCALE * (THR - speed), rng.choice([0.0, 0.003, 0.05, np.inf], (n, k)))
    force = rng.exponential(5.0, n) if rng.uniform() < 0.5 else np.full(n, np.nan)
    f = jnp.asarray
    fields = {name: None for name in Record.__dataclass_fields__}
    fields.update(
        t=f(np.arange(n) * T_ERG), q=f(q), q_r=f(q_r), q_v=f(q_v), delta=f(delta),
        delta_raw=f(rng.normal(0.5, 0.5, n)), violation=f(violation), margin_scaled=f(margin_scaled),
        wall_min=f(rng.normal(0.2, 0.2, (n, n_walls))), contact_dist_min=f(rng.normal(0.1, 0.2, (n, k))),
        contact_onsets=f(onsets), contact_onset_time=f(times), contact_speed=f(speed),
        contact_mass=f(rng.uniform(1.0, 10.0, (n, k))), moving_margin=f(moving),
        contact_time=f(rng.integers(0, 11, n) * 0.001), contact_force=f(force), nonfinite=f(nan_rows),
    )
    return Record(**fields)


def test_running_equals_summarize_on_random_records():
    """Random records (40 rows, 3 primitives, 2 walls) and 8 reference steps: ascending starts
    with repeats, at row 0, past the end; then a step at every update (a moving reference, K = T)
    and a first step after the end. Planted bugs this caught (each undone): the running minimum
    of min_distance started at 0 instead of +inf; a step's settling index one update early
    (``settled = last_bad``); the first onset's moving margin taken over the rows after it too."""
    rng = np.random.default_rng(7)
    n, k, n_walls = 40, 3, 2
    seen = {"settled": 0, "unsettled": 0, "contact": 0, "clear": 0, "first_moving": 0, "nonfinite": 0}
    for trial in range(40):
        rec = _random_record(rng, n, k, n_walls)
        starts = np.sort(rng.integers(0, n + 3 if trial % 2 else n // 3, size=8)).astype(np.int32)
        if trial % 4 == 0:
            starts[0] = 0
        if trial % 5 == 0:  # a rollout whose every step settles, bar none: a finite mean
            rec = dataclasses.replace(rec, q_r=rec.q + 0.001, nonfinite=jnp.zeros(n, bool))
            starts = np.sort(rng.choice(n, 8, replace=False)).astype(np.int32)
        if trial % 3 == 1:  # clear of every person and wall: positive distances, no onset
            rec = dataclasses.replace(rec, contact_dist_min=jnp.abs(rec.contact_dist_min) + 0.01,
                                      wall_min=jnp.abs(rec.wall_min) + 0.01,
                                      contact_onsets=jnp.zeros_like(rec.contact_onsets))
        got = check_record(rec, starts, rng.uniform(1.0, 40.0, k), rng.uniform(0.1, 2.0, k), where=f"trial {trial}")
        seen["settled"] += bool(np.isfinite(got["time_to_target_mean"]))
        seen["unsettled"] += int(got["time_to_target_unsettled"]) > 0
        seen["contact"] += int(got["contact_count"]) > 0
        seen["clear"] += float(got["min_distance"]) > 0
        seen["first_moving"] += int(got["first_contact_robot_moving"])
        seen["nonfinite"] += bool(got["nonfinite"])
    assert min(seen.values()) >= 3, f"the records must reach every case: {seen}"
    # a moving reference: a step at every update (and none before row 0), each settled on its own row
    for trial in range(4):
        rec = _random_record(rng, n, k, n_walls)
        check_record(rec, np.arange(n, dtype=np.int32), where=f"plate {trial}")
    check_record(_random_record(rng, n, k, n_walls), np.asarray([n + 2], np.int32), where="after the end")


def test_time_to_target_statistics_are_the_per_step_times_reduced():
    """The evaluator's two columns from the per-step times as the report made them before
    (numpy's mean, NaN where any step is NaN; the count of NaN steps), bit for bit below 8 steps
    (numpy adds fewer than 8 numbers in order)."""
    rng = np.random.default_rng(2)
    stats = jax.jit(metrics.time_to_target_statistics)
    for trial in range(30):
        ttt = rng.integers(0, 300, 5) * T_ERG
        if trial % 3 == 0:
            ttt[rng.integers(0, 5)] = np.nan
        mean, unsettled = stats(jnp.asarray(ttt))
        want = np.nan if np.isnan(ttt).any() else ttt.mean()
        np.testing.assert_array_equal(np.asarray(mean), want)
        assert int(unsettled) == int(np.isnan(ttt).sum())


@functools.lru_cache(maxsize=None)
def _intrusion():
    """Exp 6 shortened (0.8 s, the tiny prediction of tests/problems.py), the plate moving, a
    wall behind the base, and the person of test_mjx_contact's intrusion, fast from the start:
    the forearm reaches the arm at 0.34 s."""
    overrides = ["scenario.duration=0.8", "erg.n_pred=25", "erg.dt_pred=0.008", "human.start=0.0",
                 "human.peak_speed=2.0", "human.target=[0.0, 0.0, 0.40]", "human.shoulder=[0.60, 0.0, 0.55]",
                 "scenario.walls=[{normal=[-1.0, 0.0, 0.0], offset=0.4}]"]
    return config.build(config.load(REPO / "configs" / "exp6.toml", overrides), backend="jax")


def test_a_rollout_folds_its_own_record_rows():
    """``rollout(..., running=...)`` against the same rollout's record under summarize, one
    program each, vmapped over 4 draws of model error (payload, friction) with sensing delay,
    sensing noise and a control-loop latency, on a world with a wall, a moving person who touches
    the arm and the plate (a reference step at every update, each settled where its one update is
    inside a band of 0.55 rad: some are, some are not). Planted bug this caught (undone): the
    running rollout handing its reduction the update index one late (``k + 1``)."""
    from erg_jax.batch import evaluate
    from erg_jax.sim import mismatch

    ex = _intrusion()
    values = {"payload_mass": jnp.asarray([0.0, 3.0, 1.0, 5.0]), "friction_scale": jnp.asarray([1.0, 1.5, 0.7, 1.2]),
              "sensing_delay": jnp.asarray([0.0, 0.02, 0.01, 0.03]), "sensing_noise": jnp.asarray([0.0, 0.005, 0.0, 0.01]),
              "control_latency": jnp.asarray([0.0, 1.0, 1.0, 0.0])}
    keys = jax.random.split(jax.random.key(3), 4)
    robot_cfg = evaluate.true_robot(ex)
    starts = jnp.asarray(ex.ref_start)
    bm, el = jnp.asarray(ex.body_mass, ex.dtype), jnp.asarray(ex.energy_limit, ex.dtype)
    moving = ex.shape.moving_threshold
    band = 0.55  # rad: the arm starts 0.47-0.61 rad from the plate: its steps settle on some updates, not others

    def world(value):
        return mismatch.apply(ex.world, value, robot_cfg, t_erg=ex.t_erg)

    def record_form(value, key):
        rec = simulate.rollout(ex.params, world(value), key, ex.shape)
        return metrics.as_running(metrics.summarize(rec, starts, band, ex.t_erg, bm, el, moving))

    def running_form(value, key):
        return simulate.rollout(ex.params, world(value), key, ex.shape,
                                metrics.Running(starts, band, ex.t_erg, bm, el, moving))

    want = jax.jit(jax.vmap(record_form))(values, keys)
    got = jax.jit(jax.vmap(running_form))(values, keys)
    assert_running_equals_summarize(got, want, "exp6 intrusion")
    assert ex.shape.moving_obstacles and len(ex.ref_start) == ex.shape.n_updates, "a person moving, the plate"
    assert (np.asarray(got["contact_count"]) > 0).all(), "the person must touch the arm"
    assert np.isfinite(np.asarray(got["min_wall_distance"])).all(), "the wall is measured"
    unsettled = np.asarray(got["time_to_target_unsettled"])
    assert ((unsettled > 0) & (unsettled < ex.shape.n_updates)).all(), f"some steps settle, some not: {unsettled}"
    assert np.ptp(np.asarray(got["tracking_error_integral"])) > 1e-6, "the draws must change the rollouts"
