"""``erg-jax drive``: a plant run at its period in wall-clock time through a
:class:`~erg_jax.deploy.realtime.TwoRate`, and the log of what the loop achieved.

:func:`drive` paces the ticks as a robot's driver would (a missed slot is skipped, not
caught up), times each tick's work and each update, and writes ``timing.json`` (the
summary :func:`format_summary` prints, with the attribution of overruns of
:func:`erg_jax.deploy.timing.overrun_attribution`) and ``loop.npz`` (every tick and
update). ``erg-jax franka`` runs the same :class:`~erg_jax.deploy.realtime.TwoRate` in
libfranka's loop instead (:mod:`erg_jax.deploy.franka`).
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from erg_jax import files
from erg_jax.deploy import scheduling, timing
from erg_jax.deploy.realtime import TwoRate
from erg_jax.errors import InputError

__all__ = ["drive", "format_summary"]


def drive(ctl, step: Callable, state, references: Sequence, obstacles: Sequence, dt: float, substeps: int,
          duration: float, log_dir: pathlib.Path | None = None, say=print, mode: str = "thread",
          priority: int | None = None, **two_rate) -> dict:
    """Drive a plant through ``ctl`` for ``duration`` s of wall-clock time.

    ctl: a :class:`~erg_jax.deploy.controller.Controller`; reset here to ``state.q``.
    step: ``step(state, tau (7,) N·m, obstacles) -> state``, one plant period; the state
      has ``q`` (7,) rad and ``qd`` (7,) rad/s (reading them must wait for the step).
    state: the plant's initial state.
    references, obstacles, substeps, mode, two_rate: as for :class:`TwoRate`; the
      obstacles of update k are given to ``step`` too.
    dt: s, the plant period (the tick). A tick whose work (torque and plant step) ends
      after its slot is an overrun; the next tick waits for the next slot, as a robot's
      next cycle would (no catching up: simulated time then lags, real-time factor < 1).
    priority: None, or a SCHED_FIFO priority (1-99) for the torque loop's thread, as
      libfranka's ``RealtimeConfig.kEnforce`` gives its control thread (needs the
      right to; refused: an InputError).

    Returns the timing summary (also ``log_dir``/timing.json, with every tick's period,
    compute times and reference age in ``log_dir``/loop.npz).
    """
    if not (dt > 0):
        raise InputError("dt", dt, "must be a positive period in s")
    if priority is not None and "erg_priority" not in two_rate:
        two_rate["erg_priority"] = priority - 1 if isinstance(priority, int) and priority > 1 else 0
    loop = TwoRate(ctl, references, obstacles, substeps, mode, **two_rate)
    n_ticks = int(round(duration / dt))
    if n_ticks < 1:
        raise InputError("duration", duration, f"must be at least one tick ({dt:g} s)")
    q0, qd0 = np.asarray(state.q, np.float64), np.asarray(state.qd, np.float64)
    loop.warm_up(q0, qd0)
    np.asarray(step(state, ctl.torque(q0, qd0), loop.obs_at(0)).q)

    ends, periods, deadlines = np.zeros(n_ticks), np.zeros(n_ticks), np.zeros(n_ticks)
    switched = np.zeros(n_ticks, np.int64)
    nsw = scheduling.involuntary_switches()
    old_policy = scheduling.set_fifo(priority)
    loop.start(q0, qd0)
    steal0 = scheduling.cpu_steal_s()
    start = time.perf_counter()
    last, deadline = start, start + dt
    try:
        for i in range(n_ticks):
            c0 = nsw() if nsw else 0
            q, qd = np.asarray(state.q, np.float64), np.asarray(state.qd, np.float64)
            tau = loop.torque(i, q, qd)
            state = step(state, tau, loop.obs_at(i // substeps))
            np.asarray(state.q)  # wait for the step
            ends[i] = now = time.perf_counter()
            if nsw:
                switched[i] = nsw() - c0
            deadlines[i] = deadline
            if now > deadline:  # missed: as a robot, the next tick is the next slot (no catching up)
                deadline += dt * np.ceil((now - deadline) / dt)
            scheduling.sleep_until(deadline)
            deadline += dt
            now = time.perf_counter()
            periods[i] = now - last
            last = now
    finally:
        try:
            loop.stop()
        finally:
            scheduling.restore_priority(old_policy)
    wall = time.perf_counter() - start
    steal1 = scheduling.cpu_steal_s()
    s = loop.summary()
    upd_tick = (np.arange(n_ticks) % substeps == 0) if mode == "inline" else None
    att = timing.overrun_attribution(loop.tick_start, ends, deadlines, loop.upd_begin, loop.upd_done, dt, upd_tick,
                                     shares_gil=mode != "process", switched=switched if nsw else None)
    out = {
        "mode": mode, "prediction": getattr(ctl, "prediction", None), "ticks": n_ticks, "updates": s["updates"],
        "tick_s": dt, "wall_s": wall,
        "real_time_factor": n_ticks * dt / wall, **att, "overrun_fraction": att["overruns"] / n_ticks,
        "late_updates": s["late_updates"], "skipped_updates": s["skipped_updates"], "stale_reads": s["stale_reads"],
        "period_ms": timing.percentiles(periods * 1e3),
        "tick_work_ms": timing.percentiles((ends - np.asarray(loop.tick_start)) * 1e3),
        "update_ms": s["update_ms"], "update_latency_ms": s["update_latency_ms"],
        "reference_age_ms": s["reference_age_ms"], "torque_us": s["torque_us"],
        "reference_age_histogram": s["reference_age_histogram"],
        "update_latency_histogram": s["update_latency_histogram"],
        "switch_interval_s": (sys.getswitchinterval() if mode == "inline" or loop.switch_interval is None
                              else loop.switch_interval),
        "cpu_dispatch": scheduling.cpu_dispatch(), "torque_thread_priority": priority,
        "erg_thread_priority": loop.erg_priority,
        "cpus": os.cpu_count(), "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "cpu_steal_s": None if steal0 is None or steal1 is None else steal1 - steal0,
        "final_q": np.asarray(state.q).tolist(),
    }
    say(format_summary(out))
    if log_dir is not None:
        log_dir = pathlib.Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        files.write_text(log_dir / "timing.json", json.dumps(out, indent=2) + "\n")
        files.write_with(log_dir / "loop.npz", lambda fh: np.savez(
            fh, period_s=periods, tick_start_s=np.asarray(loop.tick_start) - start, tick_end_s=ends - start,
            torque_s=np.asarray(loop.tick_torque), involuntary_switches=switched, reference_age_s=np.asarray(loop.tick_age),
            applied_update=np.asarray(loop.tick_k), update_k=np.asarray(loop.upd_k, int),
            update_tick=np.asarray(loop.upd_tick, int), update_read_s=np.asarray(loop.upd_read) - start,
            update_begin_s=np.asarray(loop.upd_begin) - start, update_done_s=np.asarray(loop.upd_done) - start,
            update_s=np.asarray(loop.upd_done) - np.asarray(loop.upd_begin), q=np.asarray(loop.upd_q).reshape(-1, 7)))
    return out


def _stall_text(out: dict) -> str:
    t = "" if out.get("overruns_unscheduled_stall") is None else \
        f"; stalled without a context switch {out['overruns_unscheduled_stall']}"
    r = out.get("erg_rate_test") or {}
    if r.get("rate_ratio") is not None:
        lo, hi = r["rate_ratio_ci95"]
        t += (f"; overrun rate during updates / outside {r['rate_ratio']:.2f} (95 % CI {lo:.2f}–{hi:.2f}, "
              f"p = {r['p_more_during_updates']:.2g})")
    if out.get("cpu_steal_s") is not None:
        t += f"; CPU steal {1e3 * out['cpu_steal_s']:.0f} ms"
    return t


def format_summary(out: dict) -> str:
    """The drive summary as the command prints it (``out``: what :func:`drive` returns)."""
    f = lambda d, k="median": "–" if d[k] is None else f"{d[k]:.3f}"  # noqa: E731
    lines = [
        f"  {out['ticks']} ticks of {out['tick_s'] * 1e3:g} ms in {out['wall_s']:.2f} s (real-time factor "
        f"{out['real_time_factor']:.3f}), ERG {out['mode']}: {out['updates']} updates",
        f"  torque-tick overruns: {out['overruns']} ({100 * out['overrun_fraction']:.2f} %): caused by the ERG "
        f"{out['overruns_caused_by_erg']}, not {out['overruns_not_erg']} (late wake-ups {out['overruns_late_wakeup']}; "
        f"during an update {out['overruns_during_an_update']}{_stall_text(out)}); tick work median "
        f"{f(out['tick_work_ms'])} ms, p99 {f(out['tick_work_ms'], 'p99')} ms, max {f(out['tick_work_ms'], 'max')} ms",
        f"  update median {f(out['update_ms'])} ms, p99 {f(out['update_ms'], 'p99')} ms, max "
        f"{f(out['update_ms'], 'max')} ms; late {out['late_updates']}, skipped {out['skipped_updates']}, "
        f"stale reads {out['stale_reads']}",
        f"  reference age at the torque ticks: median {f(out['reference_age_ms'])} ms, p99 "
        f"{f(out['reference_age_ms'], 'p99')} ms, max {f(out['reference_age_ms'], 'max')} ms; period median "
        f"{f(out['period_ms'])} ms, p99 {f(out['period_ms'], 'p99')} ms",
    ]
    return "\n".join(lines)
