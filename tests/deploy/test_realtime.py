"""The 1 kHz loop with the ERG beside it: one ERG period of delay between the state read
and q_v applied, which the evaluator models (``RolloutShape.erg_delay = 1``), and a
torque path that never waits for a slow update."""

import dataclasses
import functools
import re
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax import config
from erg_jax.deploy import drive, timing
from erg_jax.deploy.controller import Controller
from erg_jax.errors import ErgJaxError, InputError
from erg_jax.sim import rollout as simulate

from test_controller import CONFIGS

#: max |q_drive − q_rollout| (rad) over the run, float64: the two differ only by rounding
#: (g(q) from MuJoCo C against the law's RNEA, a jitted step against the same step in a scan)
TOL = 1e-8
#: exp1 with its first reference step at 0.05 s, shortened, a short prediction (fast compiles)
OVERRIDES = ["scenario.duration=0.3", "erg.n_pred=10",
             "scenario.references=[{time=0.05,q=[0.72,0.21,0.05,-2.47,-0.07,2.69,0.75]}]"]


@functools.cache
def controller() -> Controller:
    """One compiled controller of exp1's law for these tests and test_franka's (a compile
    costs ~5 s here; every use starts with a reset)."""
    return Controller(config.load(CONFIGS / "exp1.toml", OVERRIDES).controller)


@pytest.fixture(scope="module")
def exp1():
    cfg = config.load(CONFIGS / "exp1.toml", OVERRIDES)
    ex = config.build(cfg, backend="jax")
    plant = ex.world.plant
    step = jax.jit(lambda st, tau, obs: plant.step(st, jnp.asarray(tau), obs)[0])
    refs = [np.asarray(simulate.reference_at(ex.world, k)) for k in range(ex.shape.n_updates)]
    return cfg, ex, step, refs


def _plain_loop(ctl, ex, step, refs, delay):
    """Single thread, no clock: the state at each update instant, with q_v applied at once
    (delay 0) or from the next update on (delay 1)."""
    state = ex.world.plant.init(ex.world.q0)
    ctl.reset(np.asarray(ex.world.q0))
    applied, qs = np.asarray(ex.world.q0), []
    for k in range(ex.shape.n_updates):
        q, qd = np.asarray(state.q), np.asarray(state.qd)
        qs.append(q)
        new = np.array(ctl.update(q, qd, refs[k], ex.world.obstacles))
        if not delay:
            applied = new
        for _ in range(ex.shape.substeps):
            state = step(state, ctl.torque(np.asarray(state.q), np.asarray(state.qd), q_v=applied),
                         ex.world.obstacles)
        applied = new
    return np.asarray(qs)


def test_threaded_drive_matches_the_evaluator_with_one_period_of_erg_delay(exp1, tmp_path):
    """The threaded loop, its delay forced to exactly one ERG period ("deterministic"),
    against the evaluator's rollout with erg_delay = 1 and against a plain single-thread
    loop that applies each q_v one period late; a loop without the delay differs."""
    cfg, ex, step, refs = exp1
    ctl = controller()
    out = drive.drive(ctl, step, ex.world.plant.init(ex.world.q0), refs, [ex.world.obstacles], cfg.plant["dt"],
                      ex.shape.substeps, 0.3, tmp_path, say=lambda *a: None, mode="deterministic")
    log = np.load(tmp_path / "loop.npz")
    ours = log["q"]
    assert out["updates"] == ex.shape.n_updates == 30 and out["stale_reads"] == 0 and out["late_updates"] == 0
    assert np.array_equal(log["update_tick"], 10 * np.arange(30)), "each update reads its period's first tick"
    np.testing.assert_array_equal(log["applied_update"], np.arange(300) // 10 - 1,
                                  err_msg="tick i applies update i // 10 - 1")

    rec = jax.jit(simulate.rollout, static_argnums=3)(ex.params, ex.world, jax.random.key(0),
                                                      dataclasses.replace(ex.shape, erg_delay=1))
    want = np.asarray(rec.q)
    err = np.abs(ours - want).max()
    assert err < TOL, f"max |q_drive − q_rollout(erg_delay=1)| = {err:.3g} rad"
    plain = _plain_loop(ctl, ex, step, refs, delay=1)
    np.testing.assert_allclose(want, plain, rtol=0, atol=TOL, err_msg="rollout(erg_delay=1) against a plain loop")
    assert np.array_equal(np.asarray(rec.q_v)[0], np.asarray(ex.world.q0)), "period 0 applies q0 (delay 1)"

    undelayed = _plain_loop(ctl, ex, step, refs, delay=0)
    assert np.abs(undelayed - want).max() > 1e3 * TOL, "the delay must show (else this test cannot fail)"
    assert np.abs(want[-1] - want[0]).max() > 0.01, "the arm must move"


def test_erg_delay_is_checked():
    cfg = config.load(CONFIGS / "exp1.toml", OVERRIDES)
    shape = config.build(cfg, backend="jax").shape
    with pytest.raises(InputError, match="^" + re.escape(
            "RolloutShape.erg_delay = 2: allowed: 0 (q_v applied at once) or 1 (from the next ERG update on)") + "$"):
        dataclasses.replace(shape, erg_delay=2)
    assert shape.erg_delay == 0, "the default applies each update at once"
    assert config.build(config.load(CONFIGS / "exp1.toml", OVERRIDES + ["plant.erg_delay=1"]),
                        backend="jax").shape.erg_delay == 1, "plant.erg_delay reaches the rollout"
    with pytest.raises(ErgJaxError, match=re.escape("plant.erg_delay = 2: must be an integer <= 1")):
        config.load(CONFIGS / "exp1.toml", OVERRIDES + ["plant.erg_delay=2"])


class _SlowErg:
    """A controller whose update sleeps (releasing the GIL, as XLA does) for ``update_s``."""

    def __init__(self, update_s):
        self.update_s, self.calls, self.q_v = update_s, 0, None

    def reset(self, q):
        self.q_v = np.asarray(q, np.float64)

    def update(self, q, dq, reference, obstacles=None):
        time.sleep(self.update_s)
        self.calls += 1
        self.q_v = np.asarray(q, np.float64) + 0.001 * self.calls
        return self.q_v

    def torque(self, q, dq, q_v=None, gravity=True):
        return np.asarray(q_v if q_v is not None else self.q_v) - q


@dataclasses.dataclass(frozen=True)
class _State:
    q: np.ndarray
    qd: np.ndarray


def _step(state, tau, obs):
    return _State(state.q + 1e-4 * tau, state.qd)


@pytest.mark.parametrize("mode", ["thread", "inline"])
def test_a_slow_update_delays_the_torque_only_inline(mode, tmp_path):
    """A 25 ms update (2.5 ERG periods): threaded, no torque callback waits for it (the
    applied reference is held, the late updates are counted); inline, each update tick
    overruns by the update."""
    state = _State(np.zeros(7), np.zeros(7))
    ctl = _SlowErg(0.025)
    out = drive.drive(ctl, _step, state, [np.zeros(7)], [None], 0.001, 10, 0.2, tmp_path, say=lambda *a: None,
                      mode=mode)
    log = np.load(tmp_path / "loop.npz")
    if mode == "thread":
        # Not the slowest callback: on a loaded 2-core machine the OS can preempt any one
        # of them for 15 ms or more (CI saw 15.6 ms). A loop that waited for the updates
        # would spend most of their ~200 ms inside its callbacks, every period.
        torque_s = log["torque_s"]
        assert np.median(torque_s) < 0.001, f"median torque callback {np.median(torque_s) * 1e3:.2f} ms"
        assert torque_s.sum() < 0.05, f"torque callbacks took {torque_s.sum() * 1e3:.0f} ms in all"
        assert np.sum(torque_s >= 0.005) <= 3, np.sort(torque_s)[-6:]
        assert out["late_updates"] >= 5 and out["skipped_updates"] >= 5, out
        assert out["updates"] <= 9, "a 25 ms update can run at most 8 times in 0.2 s (+1 running at the end)"
        assert np.all(log["applied_update"] <= np.arange(200) // 10 - 1), "never applied before the next period"
        assert out["reference_age_ms"]["max"] > 25.0
    else:
        assert out["updates"] == 20 and out["overruns_caused_by_erg"] >= 19, out
        assert np.sort(log["torque_s"])[-20:].min() >= 0.025


def test_on_time_updates_are_applied_exactly_one_period_later(tmp_path):
    """Threaded with a 2 ms update: tick i applies update i // 10 − 1 (or an older one when
    an update was late: counted), never a newer one; the age of the applied reference is
    the time since the state it came from was read: never under one period."""
    state = _State(np.zeros(7), np.zeros(7))
    out = drive.drive(_SlowErg(0.002), _step, state, [np.zeros(7)], [None], 0.001, 10, 0.2, tmp_path,
                      say=lambda *a: None)
    log = np.load(tmp_path / "loop.npz")
    want = np.arange(200) // 10 - 1
    assert np.all(log["applied_update"] <= want)
    on_time = np.mean(log["applied_update"][10:] == want[10:])
    # how many of the 19 updates make it in time is the machine's (CI preempts the loop for
    # 15 ms at times); a loop that delayed every update would have none on time
    assert on_time >= 0.75 and out["late_updates"] <= 4, (on_time, out)
    hist = out["reference_age_histogram"]
    assert sum(hist["counts"]) == 200 and hist["edges_ms"][:3] == [0.0, 1.0, 2.0]
    ages = log["reference_age_s"][10:][log["applied_update"][10:] == want[10:]] * 1e3
    # in wall-clock time the age is a measurement (a loop catching up after a late tick shortens it): only
    # its sign is certain; the tick indices above are what the law promises
    assert np.all(np.isfinite(ages)) and ages.min() > 0, ages.min()


def test_bad_modes_and_settings_are_named():
    state = _State(np.zeros(7), np.zeros(7))
    for kw, message in [
        ({"mode": "async"}, "mode = 'async': allowed: thread, process, inline, deterministic"),
        ({"switch_interval": 0.5}, "switch_interval = 0.5: must be in (0, 0.01] s, or None (leave it)"),
        ({"erg_priority": 100}, "erg_priority = 100: must be None (inherit), 0 (normal) or a SCHED_FIFO "
                                "priority 1..99"),
        ({"priority": 0}, "priority = 0: must be a SCHED_FIFO priority, an integer in 1..99, or None"),
    ]:
        with pytest.raises(InputError, match="^" + re.escape(message) + "$"):
            drive.drive(_SlowErg(0.0), _step, state, [np.zeros(7)], [None], 0.001, 10, 0.01, **kw)
    assert not [t for t in threading.enumerate() if t.name == "erg-jax ERG"], "no ERG thread left behind"


def test_overrun_attribution():
    """Ticks 1, 3, 5 overran by slow work, tick 4 by a late start; updates computed over
    ticks 1-2 and 4-5: sharing the GIL (a thread) the ERG may have caused ticks 1, 4, 5;
    from a process only the slow ticks 1 and 5 (tick 4 is a late wake-up)."""
    ms = 1e-3
    start = np.asarray([0.0, 1.0, 2.0, 3.0, 4.7, 5.2]) * ms
    end = start + np.asarray([0.5, 1.5, 0.5, 1.2, 0.4, 1.1]) * ms
    deadline = np.arange(1, 7) * ms
    args = (start, end, deadline, [1.2 * ms, 4.9 * ms], [2.4 * ms, 6.5 * ms], ms)
    thread = timing.overrun_attribution(*args)
    want = {"overruns": 4, "overruns_caused_by_erg": 3, "overruns_not_erg": 1, "overruns_during_an_update": 3,
            "overruns_late_wakeup": 1, "ticks_overlapping_an_update": 4, "overruns_unscheduled_stall": None,
            "overruns_preempted": None}
    assert {k: thread[k] for k in want} == want
    process = timing.overrun_attribution(*args, shares_gil=False)
    assert process["overruns_caused_by_erg"] == 2 and process["overruns_not_erg"] == 2
    # measured switches: tick 1 was switched out (the ERG may have taken its CPU); the slow
    # ticks 3 and 5 were not (stalls the kernel did not schedule: not the ERG's)
    switched = [0, 1, 0, 0, 0, 0]
    process = timing.overrun_attribution(*args, shares_gil=False, switched=switched)
    assert (process["overruns_caused_by_erg"], process["overruns_unscheduled_stall"], process["overruns_preempted"]) \
        == (1, 2, 1)
    assert timing.overrun_attribution(*args, switched=switched)["overruns_caused_by_erg"] == 3, \
        "sharing the GIL, a thread can be held up without a switch"
    assert thread["erg_rate_test"]["overruns_during"] == 3 and thread["erg_rate_test"]["ticks_during"] == 4
    inline = timing.overrun_attribution(start, end, deadline, [], [], ms, np.arange(6) % 3 == 0)
    assert inline["overruns_caused_by_erg"] == 1 and inline["overruns"] == 4  # tick 3 ran an update


@pytest.mark.parametrize("x_in,n_in,x_out,n_out", [(6, 16176, 18, 43824), (9, 100, 1, 900), (0, 50, 3, 50)])
def test_rate_test_against_the_binomial_sums(x_in, n_in, x_out, n_out):
    """The p-value is the binomial tail summed term by term; the interval's ends are where
    the one-sided tails are 2.5 % (Clopper–Pearson's definition), mapped to rate ratios."""
    from math import comb

    r = timing.rate_test(x_in, n_in, x_out, n_out)
    x, pi0 = x_in + x_out, n_in / (n_in + n_out)
    tail = lambda p, ks: sum(comb(x, k) * p ** k * (1 - p) ** (x - k) for k in ks)  # noqa: E731
    assert r["p_more_during_updates"] == pytest.approx(tail(pi0, range(x_in, x + 1)), rel=1e-9)
    assert r["rate_ratio"] == pytest.approx((x_in / n_in) / (x_out / n_out), rel=1e-12)
    to_p = lambda ratio: ratio * n_in / (ratio * n_in + n_out)  # noqa: E731  (the ratio's proportion)
    lo, hi = r["rate_ratio_ci95"]
    if x_in > 0:
        assert tail(to_p(lo), range(x_in, x + 1)) == pytest.approx(0.025, rel=1e-6)
    else:
        assert lo == 0.0
    assert tail(to_p(hi), range(x_in + 1)) == pytest.approx(0.025, rel=1e-6)
    assert lo <= r["rate_ratio"] <= hi
    assert timing.rate_test(0, 10, 0, 10)["rate_ratio"] is None


def test_percentiles_and_histogram_of_a_run():
    """The summaries the drive and franka logs hold: NumPy's percentiles, None when nothing
    was measured; one count per bin of AGE_BINS_MS, the last bin open above."""
    a = np.arange(1, 1001, dtype=np.float64) / 10  # 0.1 .. 100 ms
    p = timing.percentiles(a)
    assert p == {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
                 "p999": float(np.percentile(a, 99.9)), "max": 100.0}
    assert timing.percentiles([]) == {"median": None, "p99": None, "p999": None, "max": None}
    h = timing.histogram_ms([0.0, 0.5, 1.0, 39.9, 40.0, 59.9, 60.0, 1e6])
    assert h["edges_ms"][-4:] == [40.0, 60.0, 100.0, "inf"] and len(h["counts"]) == len(timing.AGE_BINS_MS) - 1
    assert h["counts"][:2] == [2, 1] and h["counts"][39] == 1 and h["counts"][-3:] == [2, 1, 1]
