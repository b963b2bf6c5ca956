"""What each metric of metrics.json means, on hand-made records whose answers are known by hand."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax.sim import metrics
from erg_jax.sim.rollout import VIOLATIONS, Record

T_ERG = 0.01
TOL = 0.05
N = 100


def _record(err, q_v_gap=None, delta=None, delta_raw=None, violation=None, wall=None, nonfinite=None) -> Record:
    """A record of N rows whose joint error ‖q_r − q‖ is ``err`` (N,) rad (on joint 2, sign
    alternating, so only its norm counts); the other fields are neutral unless given."""
    err = np.asarray(err, np.float64)
    n = err.size
    q = np.tile(np.array([0.1, -0.2, 0.0, -1.5, 0.0, 1.2, 0.4]), (n, 1))  # joint 2 at 0: ‖e‖ = err exactly
    q_r = q.copy()
    q_r[:, 2] += err * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    q_v = q_r.copy()
    if q_v_gap is not None:
        q_v[:, 5] -= q_v_gap
    f = jnp.asarray
    fields = {name: None for name in Record.__dataclass_fields__}
    fields.update(
        t=f(np.arange(n) * T_ERG), q=f(q), q_r=f(q_r), q_v=f(q_v),
        delta=f(np.ones(n) if delta is None else delta),
        delta_raw=f(np.ones(n) if delta_raw is None else delta_raw),
        violation=f(np.zeros((n, len(VIOLATIONS))) if violation is None else violation),
        wall_dist=f(np.zeros((n, 0)) if wall is None else wall),
        wall_min=f(np.zeros((n, 0)) if wall is None else wall),
        sphere_dist=f(np.zeros((n, 0))), capsule_dist=f(np.zeros((n, 0))), contact_dist_min=f(np.zeros((n, 0))),
        contact_onsets=f(np.zeros((n, 0), np.int32)), contact_onset_time=f(np.zeros((n, 0))),
        contact_speed=f(np.zeros((n, 0))), contact_mass=f(np.zeros((n, 0))), moving_margin=f(np.zeros((n, 0))),
        contact_time=f(np.zeros(n)),
        contact_force=f(np.full(n, np.nan)),
        nonfinite=f(np.zeros(n, bool) if nonfinite is None else nonfinite),
    )
    return Record(**fields)


def _ttt(err, starts):
    return np.asarray(metrics.time_to_target(_record(err), jnp.asarray(starts), TOL, T_ERG))


def _err(bad_rows, n=N, big=0.3, small=0.01):
    """Error ``big`` on the rows in ``bad_rows`` (a boolean mask or index array), ``small`` elsewhere."""
    e = np.full(n, small)
    e[bad_rows] = big
    return e


def test_time_to_target_is_from_the_step_to_the_last_entry_into_the_band():
    # step at update 10; the error is outside the band until update 46, inside from 47 on
    np.testing.assert_allclose(_ttt(_err(np.arange(0, 47)), [10]), [0.37], rtol=1e-12)
    # inside the band from the step on: 0 s
    np.testing.assert_allclose(_ttt(_err(np.arange(0, 10)), [10]), [0.0], atol=1e-15)
    # the band is strict: ‖e‖ = tolerance is outside it
    e = _err(np.arange(0, 47))
    e[60] = TOL
    np.testing.assert_allclose(_ttt(e, [10]), [0.51], rtol=1e-12)


def test_time_to_target_equals_a_brute_force_over_random_steps():
    """Per step, scan its rows by hand: random errors, ascending starts with repeats, a start at
    row 0 and starts past the end (the evaluator's moving references step at every update). A
    step still outside the band on the record's last row never settled, also where the next step
    was due after the end (the bug this caught: such a step settled "at the end")."""
    rng = np.random.default_rng(3)
    n, k = 40, 8  # one shape for every trial: one compilation
    for trial in range(40):
        err = np.where(rng.uniform(size=n) < rng.uniform(0.1, 0.9), 0.3, 0.01)
        starts = np.sort(rng.integers(0, n + 3 if trial % 2 else n // 3, size=k))
        if trial % 4 == 0:
            starts[0] = 0
        want = []
        for j, start in enumerate(starts):
            end = starts[j + 1] if j + 1 < len(starts) else n
            rows = [i for i in range(start, min(end, n)) if err[i] >= TOL]
            settled = (rows[-1] + 1) if rows else start
            want.append((settled - start) * T_ERG if settled < min(end, n) and start < n else np.nan)
        np.testing.assert_allclose(_ttt(err, starts), want, rtol=1e-12, atol=1e-15, err_msg=f"{trial}: {starts}")


def test_leaving_the_band_again_resets_the_settling_time():
    # in the band at 30, out again at 50–55, in for good from 56: settled at 56
    bad = np.zeros(N, bool)
    bad[:30] = bad[50:56] = True
    np.testing.assert_allclose(_ttt(_err(bad), [10]), [0.46], rtol=1e-12)


def test_a_step_that_never_settles_is_nan():
    assert np.isnan(_ttt(_err(np.arange(0, N)), [10])).all()
    # out of the band on the last update: never settled "for good"
    assert np.isnan(_ttt(_err(np.array([5, N - 1])), [10])).all()
    # a step after the end of the record has no settling time either
    assert np.isnan(_ttt(_err(np.arange(0, 20)), [N + 5])).all()
    # a rollout gone non-finite (NaN from update 30 on) never settles: NaN is outside the band
    e = _err(np.arange(0, 20))
    e[30:] = np.nan
    assert np.isnan(_ttt(e, [10])).all()


def test_two_steps_each_timed_from_its_own_start_until_the_next_one():
    # step 1 at 10 settles at 40; step 2 at 60 settles at 81
    bad = np.zeros(N, bool)
    bad[10:40] = bad[60:81] = True
    np.testing.assert_allclose(_ttt(_err(bad), [10, 60]), [0.30, 0.21], rtol=1e-12)
    # step 1 still outside the band on update 59, the last before step 2: NaN, although
    # the error is inside the band at 60 (that belongs to step 2)
    bad = np.zeros(N, bool)
    bad[10:60] = bad[60:70] = True
    ttt = _ttt(_err(bad), [10, 60])
    assert math.isnan(ttt[0]) and ttt[1] == pytest.approx(0.10, rel=1e-12)


def test_summary_scalars_mean_what_the_units_say():
    e = np.zeros(N)
    e[20:40] = 0.5  # 20 updates of 0.5 rad
    e[-1] = 0.02
    gap = np.zeros(N)
    gap[-1] = 0.03
    delta = np.ones(N)
    delta[[3, 4, 5, 50, 51]] = 0.0  # 5 of 100 updates at standstill
    delta_raw = np.linspace(1.0, 2.0, N)
    delta_raw[70] = -0.25
    viol = np.zeros((N, len(VIOLATIONS)))
    viol[12, VIOLATIONS.index("violation_wall")] = 0.004
    viol[13, VIOLATIONS.index("violation_wall")] = 0.002
    viol[90, VIOLATIONS.index("violation_torque")] = 1.5
    wall = np.full((N, 2), 0.3)
    wall[33, 1] = 0.012
    nonfinite = np.zeros(N, bool)
    rec = _record(e, q_v_gap=gap, delta=delta, delta_raw=delta_raw, violation=viol, wall=wall, nonfinite=nonfinite)
    m = metrics.to_json(metrics.summarize(rec, jnp.asarray([0]), TOL, T_ERG))
    assert m["tracking_error_integral"] == pytest.approx(20 * 0.5 * T_ERG + 0.02 * T_ERG, rel=1e-12)  # rad·s
    assert m["standstill_fraction"] == pytest.approx(0.05, rel=1e-12)
    assert m["final_error"] == pytest.approx(0.02, rel=1e-12)
    assert m["final_reference_gap"] == pytest.approx(0.03, rel=1e-12)  # ‖q_r − q_v‖ at the end, not q
    assert m["min_dsm"] == pytest.approx(-0.25, rel=1e-12)
    assert m["min_wall_distance"] == pytest.approx(0.012, rel=1e-12)
    assert m["violation_wall"] == pytest.approx(0.004) and m["violation_torque"] == pytest.approx(1.5)
    assert all(m[k] == 0.0 for k in VIOLATIONS if k not in ("violation_wall", "violation_torque"))
    # out of the band (0.5 rad) until update 39, inside (0 and 0.02 rad) from 40 on
    assert m["time_to_target"] == [pytest.approx(0.40, rel=1e-12)]
    assert m["nonfinite"] is False and m["contact_force_max"] is None
    # no walls: no distance (null), not 0; a second step at 95 that never settles: null
    e[-1] = 0.3
    m0 = metrics.to_json(metrics.summarize(_record(e), jnp.asarray([0, 95]), TOL, T_ERG))
    assert m0["min_wall_distance"] is None and m0["time_to_target"] == [pytest.approx(0.40), None]
    nonfinite[77] = True
    m1 = metrics.to_json(metrics.summarize(_record(e, nonfinite=nonfinite), jnp.asarray([0]), TOL, T_ERG))
    assert m1["nonfinite"] is True


def test_moving_margin_is_negative_exactly_at_a_robot_moving_onset_by_brute_force():
    """rollout.moving_margins against a step-by-step walk of random periods (distances near 0,
    speeds either side of the threshold, primitives already inside at the period's start): its
    value, and that it is < 0 exactly where the period's first onset had the robot moving
    towards the person faster than the threshold (what contact_robot_moving counts)."""
    from erg_jax.sim.rollout import MOVING_SCALE, moving_margins

    rng = np.random.default_rng(0)
    thr = 0.02
    sign_checked = 0
    for trial in range(300):
        sub, k = 10, 3
        dist = rng.choice([-0.02, -0.003, 0.0, 0.002, 0.05, 0.3], (sub, k)) * (0.5 + rng.random((sub, k)))
        speed = rng.choice([-0.2, 0.0, 0.019, 0.021, 0.3], (sub, k)) + 1e-4 * rng.standard_normal((sub, k))
        inside_prev = rng.random(k) < 0.3
        inside = dist < 0.0
        onset = inside & ~np.concatenate([inside_prev[None], inside[:-1]], axis=0)
        first = np.argmax(onset, axis=0)
        got = np.asarray(moving_margins(jnp.asarray(dist), jnp.asarray(speed), jnp.asarray(onset), jnp.asarray(first),
                                        thr))
        for j in range(k):
            values, seen, prev = [], False, bool(inside_prev[j])
            moving = False
            for i in range(sub):
                d, v = dist[i, j], speed[i, j]
                if d < 0.0 and not prev and not seen:  # the period's first onset
                    values.append(MOVING_SCALE * (thr - v))
                    seen, moving = True, v > thr
                elif d >= 0.0:
                    values.append(max(d, MOVING_SCALE * (thr - v)))
                else:
                    values.append(math.inf)
                prev = d < 0.0
            assert got[j] == pytest.approx(min(values), abs=1e-15), (trial, j)
            assert (got[j] < 0) == moving, (trial, j, got[j])
            sign_checked += moving
    assert sign_checked > 50, "the trials must hold robot-moving onsets"


def test_the_harm_scores_of_summarize():
    """moving_contact_margin is the record's smallest moving_margin; energy_margin 1 − the largest
    onset energy ratio (1 without contact)."""
    rec = _record(np.zeros(4))
    out = metrics.summarize(rec, jnp.asarray([0]), TOL, T_ERG)
    assert float(out["moving_contact_margin"]) == math.inf and float(out["energy_margin"]) == 1.0
    f = jnp.asarray
    rec = Record(**{**vars(rec), "moving_margin": f([[0.3, 0.2], [0.05, -0.001], [0.4, 0.4], [0.1, 0.2]]),
                    "contact_dist_min": f(np.zeros((4, 2))), "contact_onsets": f(np.asarray([[0, 0], [0, 1], [0, 0],
                                                                                             [0, 0]], np.int32)),
                    "contact_onset_time": f(np.zeros((4, 2))), "contact_speed": f(np.full((4, 2), 0.5)),
                    "contact_mass": f(np.full((4, 2), 8.0))})
    out = metrics.summarize(rec, jnp.asarray([0]), TOL, T_ERG, np.asarray([4.4, 2.0]), np.asarray([0.11, 1.3]))
    assert float(out["moving_contact_margin"]) == -0.001 and int(out["contact_robot_moving"]) == 1
    mu = 1 / (1 / 2.0 + 1 / 8.0)
    np.testing.assert_allclose(float(out["energy_margin"]), 1.0 - 0.5 * mu * 0.25 / 1.3, rtol=1e-12)


def test_first_contact_robot_moving_and_its_margin_by_brute_force():
    """first_contact_robot_moving against a walk over hand-made records: 1 exactly where an onset
    at the earliest onset time (any primitive; ties included) had the robot moving towards the
    person faster than the threshold; later robot-moving onsets do not count, and no contact is 0.
    first_contact_moving_margin: the records' moving margins before the first onset's period and,
    in it, of the first onsets (the others' clipped at 0); < 0 exactly where the first is 1 when
    the margins are as rollout.moving_margins makes them (1 s · (threshold − v) at an onset, ≥ 0
    outside)."""
    from erg_jax.sim.rollout import MOVING_SCALE

    rng = np.random.default_rng(1)
    thr = 0.02
    n, k = 6, 3
    base = _record(np.zeros(n))
    first = jax.jit(lambda rec: (lambda o: (o["first_contact_robot_moving"], o["first_contact_moving_margin"]))(
        metrics.summarize(rec, jnp.asarray([0]), TOL, T_ERG)))
    ones = later = 0
    for trial in range(200):
        onsets = (rng.random((n, k)) < 0.25).astype(np.int32) * rng.integers(1, 3, (n, k))
        # onset times inside their period, on a coarse grid so that ties across primitives occur
        times = (np.arange(n)[:, None] + rng.integers(0, 3, (n, k)) / 3.0) * T_ERG
        speed = rng.choice([-0.1, 0.0, 0.019, 0.021, 0.3], (n, k))
        margin = np.where(onsets > 0, MOVING_SCALE * (thr - speed), rng.choice([0.0, 0.003, 0.05, np.inf], (n, k)))
        f = jnp.asarray
        rec = Record(**{**vars(base), "contact_onsets": f(onsets), "contact_onset_time": f(times),
                        "contact_speed": f(speed), "contact_dist_min": f(np.zeros((n, k))),
                        "contact_mass": f(np.full((n, k), 8.0)), "moving_margin": f(margin)})
        got, got_margin = (float(x) for x in first(rec))
        cells = [(times[i, j], speed[i, j]) for i in range(n) for j in range(k) if onsets[i, j] > 0]
        if not cells:
            want, want_margin = 0, margin.min()
        else:
            t0 = min(t for t, _ in cells)
            want = int(any(v > thr for t, v in cells if t == t0))
            later += int(not want and any(v > thr for _, v in cells))
            p0 = min(i for i in range(n) for j in range(k) if onsets[i, j] > 0)
            values = [margin[i, j] for i in range(p0) for j in range(k)]
            values += [margin[p0, j] if onsets[p0, j] > 0 and times[p0, j] == t0 else max(margin[p0, j], 0.0)
                       for j in range(k)]
            want_margin = min(values)
        assert got == want, (trial, got, want)
        assert got_margin == want_margin and (got_margin < 0) == bool(want), (trial, got_margin, want_margin)
        ones += want
    assert ones > 20 and later > 20, "the records must hold both kinds of first onset"
