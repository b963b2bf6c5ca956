"""A wall-clock-paced robot loop through the single-instance controller.

``drive`` runs a plant at its period in real time: every tick reads q, q̇,
computes ``Controller.torque`` and steps the plant; every ``substeps``-th tick
first runs ``Controller.update``. The loop sleeps to the next tick's deadline
and logs what it achieved: tick periods, compute times of update and torque,
and deadline overruns. On a real robot ``step`` is the robot's driver (e.g.
libfranka's 1 kHz callback) and the ERG update would run in its own 100 Hz
thread; here both share one thread, so an update longer than a tick shows up
as an overrun. ``erg-jax drive`` assembles a simulated plant for it from a
scenario config.
"""

from __future__ import annotations

import json
import pathlib
import time
from collections.abc import Callable, Sequence

import numpy as np

from erg_jax import files
from erg_jax.errors import InputError

__all__ = ["drive"]


def drive(ctl, step: Callable, state, references: Sequence, obstacles: Sequence, dt: float, substeps: int,
          duration: float, log_dir: pathlib.Path | None = None, say=print) -> dict:
    """Drive a plant through ``ctl`` for ``duration`` s of wall-clock time.

    ctl: a :class:`~erg_jax.deploy.controller.Controller`; reset here to ``state.q``.
    step: ``step(state, tau (7,) N·m, obstacles) -> state``, one plant period; the state
      has ``q`` (7,) rad and ``qd`` (7,) rad/s (reading them must wait for the step).
    state: the plant's initial state.
    references: what ``ctl.update`` gets at ERG update k (a (7,) joint vector or a
      pose), one per update; after the last, the last is held.
    obstacles: the obstacles at update k (as ``ctl.update`` takes them), one per
      update (a single entry: static); given to ``step`` too; the last is held.
    dt: s, the plant period (the tick); substeps: plant ticks per ERG update.

    Returns the timing summary (also ``log_dir``/timing.json, with every tick's
    period and compute times in ``log_dir``/loop.npz).
    """
    if not (dt > 0):
        raise InputError("dt", dt, "must be a positive period in s")
    if not (isinstance(substeps, int) and substeps >= 1):
        raise InputError("substeps", substeps, "must be an integer ≥ 1 (plant ticks per ERG update)")
    if not (len(references) and len(obstacles)):
        raise InputError("references, obstacles", (len(references), len(obstacles)),
                         "need at least one entry each (one per ERG update)")
    n_ticks = int(round(duration / dt))
    if n_ticks < 1:
        raise InputError("duration", duration, f"must be at least one tick ({dt:g} s)")
    ref_at = lambda k: references[min(k, len(references) - 1)]  # noqa: E731
    obs_at = lambda k: obstacles[min(k, len(obstacles) - 1)]  # noqa: E731
    q0 = np.asarray(state.q)
    # warm up (compile) outside the timed loop
    ctl.reset(q0)
    ctl.update(q0, np.asarray(state.qd), ref_at(0), obs_at(0))
    np.asarray(step(state, ctl.torque(q0, np.asarray(state.qd)), obs_at(0)).q)
    ctl.reset(q0)

    t_upd, t_tor, periods, overruns = [], [], [], 0
    qs = []
    start = time.perf_counter()
    last = start
    for i in range(n_ticks):
        deadline = start + (i + 1) * dt
        q, qd = np.asarray(state.q), np.asarray(state.qd)
        k = i // substeps
        obs = obs_at(k)
        if i % substeps == 0:
            t0 = time.perf_counter()
            ctl.update(q, qd, ref_at(k), obs)
            t_upd.append(time.perf_counter() - t0)
            qs.append(q)
        t0 = time.perf_counter()
        tau = ctl.torque(q, qd)
        t_tor.append(time.perf_counter() - t0)
        state = step(state, tau, obs)
        np.asarray(state.q)  # wait for the step
        now = time.perf_counter()
        if now > deadline:
            overruns += 1
        else:
            time.sleep(max(0.0, deadline - now - 2e-4))
            while time.perf_counter() < deadline:  # spin the last 0.2 ms
                pass
        now = time.perf_counter()
        periods.append(now - last)
        last = now
    wall = time.perf_counter() - start
    ms = lambda a, p: float(np.percentile(np.asarray(a) * 1e3, p))  # noqa: E731
    out = {
        "ticks": n_ticks, "updates": len(t_upd), "tick_s": dt, "wall_s": wall, "real_time_factor": n_ticks * dt / wall,
        "overruns": overruns, "overrun_fraction": overruns / n_ticks,
        "period_ms": {"median": ms(periods, 50), "p99": ms(periods, 99), "max": float(np.max(periods) * 1e3)},
        "update_ms": {"median": ms(t_upd, 50), "p99": ms(t_upd, 99), "max": float(np.max(t_upd) * 1e3)},
        "torque_us": {"median": ms(t_tor, 50) * 1e3, "p99": ms(t_tor, 99) * 1e3},
        "final_q": np.asarray(state.q).tolist(),
    }
    say(f"  {n_ticks} ticks of {dt * 1e3:g} ms in {wall:.2f} s (real-time factor {out['real_time_factor']:.2f}); "
        f"overruns {overruns} ({100 * out['overrun_fraction']:.1f} %); period median {out['period_ms']['median']:.3f} "
        f"ms, p99 {out['period_ms']['p99']:.3f} ms; update median {out['update_ms']['median']:.3f} ms, torque "
        f"median {out['torque_us']['median']:.0f} µs")
    if log_dir is not None:
        log_dir = pathlib.Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        files.write_text(log_dir / "timing.json", json.dumps(out, indent=2) + "\n")
        files.write_with(log_dir / "loop.npz", lambda fh: np.savez(
            fh, period_s=np.asarray(periods), update_s=np.asarray(t_upd), torque_s=np.asarray(t_tor), q=np.asarray(qs)))
    return out
