"""Timing statistics of a real-time run, as the drive and franka logs report them.

- :func:`percentiles` and :func:`histogram_ms`: the summaries of a run's ticks and
  updates (:meth:`~erg_jax.deploy.realtime.TwoRate.summary`, :mod:`erg_jax.deploy.drive`,
  :mod:`erg_jax.deploy.franka`).
- :func:`overrun_attribution`: which late ticks an ERG update can have caused, and
  :func:`rate_test`: whether ticks overlapping an update overrun more often than the others.
- :func:`controller_latency`: the controller's update (and torque) time, called as a robot
  loop calls them: the one measurement of the benchmarks and of the guide.
"""

from __future__ import annotations

import numpy as np

__all__ = ["AGE_BINS_MS", "percentiles", "histogram_ms", "overrun_attribution", "rate_test", "controller_latency"]

#: Edges (ms) of the histograms of reference age and update latency in the drive log;
#: the last bin holds everything above its lower edge.
AGE_BINS_MS = tuple(float(x) for x in range(0, 41)) + (60.0, 100.0, float("inf"))


def percentiles(a) -> dict:
    """``{"median", "p99", "p999", "max"}`` of the values ``a`` (any shape, in their own
    unit), as floats; each None where ``a`` is empty."""
    a = np.asarray(a, np.float64)
    if a.size == 0:
        return {"median": None, "p99": None, "p999": None, "max": None}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "p999": float(np.percentile(a, 99.9)), "max": float(a.max())}


def histogram_ms(a_ms) -> dict:
    """Counts of ``a_ms`` (ms) per bin of :data:`AGE_BINS_MS`: ``{"edges_ms": [...],
    "counts": [...]}`` (bin j holds edges[j] ≤ x < edges[j+1]; the last edge is "inf")."""
    edges = np.asarray(AGE_BINS_MS)
    counts = np.histogram(np.asarray(a_ms, np.float64), bins=edges)[0]
    return {"edges_ms": [float(e) for e in edges[:-1]] + ["inf"], "counts": [int(c) for c in counts]}


def overrun_attribution(tick_start, tick_end, deadline, upd_begin, upd_done, dt, update_tick=None,
                        shares_gil: bool = True, switched=None) -> dict:
    """Which overrun ticks an ERG update can have caused.

    tick_start, tick_end, deadline: (N,) s, each tick's start (after its wake-up), the end
    of its work (torque and plant step) and its deadline (its slot's end, slot dt s long);
    upd_begin, upd_done: (U,) s, each update's compute. update_tick: (N,) bool, ticks that
    ran an update inside (inline mode), or None. shares_gil: the ERG runs in the torque
    loop's interpreter (a thread), so it can delay a tick's start too.

    An overrun (end > deadline) is caused by the ERG if the tick ran an update inside
    (inline), or if an update was computing during the tick and either the tick's own work
    was slow (≥ dt / 2: a core or the GIL taken) or, sharing the GIL, it started late (≥ dt
    / 2 into its slot). A tick that woke late with nothing shared (a process) while its work
    stayed short is a late wake-up: the OS's or the machine's. ``overruns_during_an_update``
    is the plain upper bound (any overlap).

    switched: (N,) int or None, the torque thread's involuntary context switches during
    each tick's work (``getrusage(RUSAGE_THREAD).ru_nivcsw``,
    :func:`erg_jax.deploy.scheduling.involuntary_switches`). An ERG in another process
    shares no lock with the loop: it can take the loop's time only by taking its CPU,
    which the kernel records as an involuntary switch of the loop's thread. So, not
    sharing the GIL, a slow tick without one was stopped by something the kernel did not
    schedule (the hypervisor taking the virtual CPU, an interrupt, a fault), not by the
    ERG, and is counted in ``overruns_unscheduled_stall``. None: not measured, and every
    slow overlapping tick is counted as the ERG's.

    ``erg_rate_test`` compares the overrun rate of ticks overlapping an update with that
    of the others, whatever the cause (:func:`rate_test`).
    """
    start, end, dl = (np.asarray(x, np.float64) for x in (tick_start, tick_end, deadline))
    over = end > dl
    b, d = np.asarray(upd_begin, np.float64), np.asarray(upd_done, np.float64)
    order = np.argsort(b)
    b, d = b[order], d[order]
    slot = dl - dt
    # an update overlaps [slot start, end] if it began before end and finished after the slot began
    j = np.searchsorted(b, end, side="right")  # updates begun by the tick's end
    done_max = np.maximum.accumulate(d) if d.size else d
    overlap = np.zeros_like(over)
    has = j > 0
    overlap[has] = done_max[j[has] - 1] > np.minimum(start, slot)[has]
    slow = (end - start) >= dt / 2
    late = (start - slot) >= dt / 2
    stall = np.zeros_like(over)
    if switched is not None and not shares_gil:
        stall = over & slow & (np.asarray(switched) == 0)
    erg = over & overlap & (slow | (late & shares_gil)) & ~stall
    if update_tick is not None:
        erg = erg | (over & np.asarray(update_tick, bool))
    return {"overruns": int(over.sum()), "overruns_caused_by_erg": int(erg.sum()),
            "overruns_not_erg": int((over & ~erg).sum()), "overruns_during_an_update": int((over & overlap).sum()),
            "overruns_late_wakeup": int((over & late & ~slow).sum()),
            "overruns_unscheduled_stall": int(stall.sum()) if switched is not None and not shares_gil else None,
            "overruns_preempted": None if switched is None else int((over & (np.asarray(switched) > 0)).sum()),
            "ticks_overlapping_an_update": int(overlap.sum()),
            "erg_rate_test": rate_test(int((over & overlap).sum()), int(overlap.sum()), int((over & ~overlap).sum()),
                                       int((~overlap).sum()))}


def rate_test(x_in: int, n_in: int, x_out: int, n_out: int) -> dict:
    """Are overruns more frequent on ticks overlapping an ERG update (x_in of n_in) than on
    the others (x_out of n_out)? Given x = x_in + x_out overruns, x_in is binomial(x,
    π0 = n_in / (n_in + n_out)) if the update changes nothing (rare events at one rate).
    Returns the rate ratio (in / out) with its exact 95 % interval (Clopper–Pearson on
    x_in / x, mapped to the ratio) and the one-sided p-value of "more overruns during
    updates" (scipy's exact binomial test); None where there is nothing to compare."""
    from scipy import stats

    out = {"overruns_during": x_in, "ticks_during": n_in, "overruns_outside": x_out, "ticks_outside": n_out,
           "rate_ratio": None, "rate_ratio_ci95": None, "p_more_during_updates": None}
    x = x_in + x_out
    if n_in == 0 or n_out == 0 or x == 0:
        return out
    pi0 = n_in / (n_in + n_out)
    test = stats.binomtest(x_in, x, pi0, alternative="greater")
    ci = stats.binomtest(x_in, x, pi0).proportion_ci(0.95, method="exact")
    ratio = lambda p: float("inf") if p >= 1 else p / (1 - p) * n_out / n_in  # noqa: E731
    out.update(rate_ratio=ratio(x_in / x), rate_ratio_ci95=[ratio(ci.low), ratio(ci.high)],
               p_more_during_updates=float(test.pvalue))
    return out


def controller_latency(ctl, q0, q_r, obstacles, repeats: int, warmup: int, torques_per_update: int = 0,
                       seed: int = 0) -> dict:
    """Time a :class:`~erg_jax.deploy.controller.Controller` called as a robot loop calls it
    (numpy in, numpy out): after a first call (it compiles; ``compile_s``) and ``warmup``
    calls, ``repeats`` calls of ``ctl.update(q0, dq, q_r, obstacles)`` with a fresh random
    joint velocity dq (0.1 rad/s standard deviation, numpy's PCG64 from ``seed``), each
    followed by ``torques_per_update`` calls of ``ctl.torque(q0, dq)`` (ten: the 1 kHz
    pattern of a 10 ms ERG period). Returns ``{"compile_s", "update_s": (repeats,),
    "torque_s": (repeats · torques_per_update,)}``, times in s."""
    import time

    q0 = np.asarray(q0, np.float64)
    ctl.reset(q0)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    ctl.update(q0, np.zeros(q0.shape), q_r, obstacles)
    if torques_per_update:
        ctl.torque(q0, np.zeros(q0.shape))
    compile_s = time.perf_counter() - t0
    update, torque = [], []
    for i in range(repeats + warmup):
        dq = 0.1 * rng.standard_normal(q0.shape)
        t = time.perf_counter()
        ctl.update(q0, dq, q_r, obstacles)
        t1 = time.perf_counter()
        ticks = []
        for _ in range(torques_per_update):
            t2 = time.perf_counter()
            ctl.torque(q0, dq)
            ticks.append(time.perf_counter() - t2)
        if i >= warmup:
            update.append(t1 - t)
            torque.extend(ticks)
    return {"compile_s": compile_s, "update_s": np.asarray(update), "torque_s": np.asarray(torque)}
