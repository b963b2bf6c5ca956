"""A wall-clock-paced robot loop through the single-instance controller.

``erg-jax drive CONFIG|TUNED`` runs the simulated arm (the JAX plant) at
1 kHz real time: every tick reads q, q̇, computes ``Controller.torque`` and
steps the plant; every 10th tick first runs ``Controller.update``. The loop
sleeps to the next tick's deadline and logs what it achieved: tick periods,
compute times of update and torque, and deadline overruns. On a real robot
the plant step is the robot's driver (e.g. libfranka's 1 kHz callback) and
the ERG update would run in its own 100 Hz thread; here both share one
thread, so an update longer than a tick shows up as an overrun.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

__all__ = ["drive"]


def drive(ctl, ex, duration: float, log_dir: pathlib.Path | None = None, say=print) -> dict:
    """Drive ``ex``'s plant through ``ctl`` for ``duration`` s of wall-clock time."""
    import jax
    import jax.numpy as jnp

    from erg_jax.sim import rollout as simulate

    plant, setup = ex.world.plant, ex.shape
    step = jax.jit(lambda st, tau, obs: plant.step(st, jnp.asarray(tau, st.q.dtype), obs)[0])
    state = plant.init(ex.world.q0)
    ctl.reset(np.asarray(ex.world.q0))
    dt = float(ex.config.plant["dt"])
    n_ticks = int(round(duration / dt))
    obstacles_at = (lambda k: jax.tree.map(lambda x: x[min(k, setup.n_updates - 1)], ex.world.obstacles)) \
        if setup.moving_obstacles else (lambda k: ex.world.obstacles)
    # warm up (compile) outside the timed loop
    obs0 = obstacles_at(0)
    ctl.update(np.asarray(state.q), np.asarray(state.qd), np.asarray(simulate.reference_at(ex.world, 0)), obs0)
    jax.block_until_ready(step(state, ctl.torque(np.asarray(state.q), np.asarray(state.qd)), obs0))
    ctl.reset(np.asarray(ex.world.q0))
    refs = [np.asarray(simulate.reference_at(ex.world, k)) for k in range(setup.n_updates)]

    t_upd, t_tor, periods, overruns = [], [], [], 0
    qs = []
    start = time.perf_counter()
    last = start
    for i in range(n_ticks):
        deadline = start + (i + 1) * dt
        q, qd = np.asarray(state.q), np.asarray(state.qd)
        k = i // setup.substeps
        obs = obstacles_at(k)
        if i % setup.substeps == 0:
            t0 = time.perf_counter()
            ctl.update(q, qd, refs[min(k, len(refs) - 1)], obs)
            t_upd.append(time.perf_counter() - t0)
            qs.append(q)
        t0 = time.perf_counter()
        tau = ctl.torque(q, qd)
        t_tor.append(time.perf_counter() - t0)
        state = step(state, tau, obs)
        jax.block_until_ready(state.q)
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
        "ticks": n_ticks, "tick_s": dt, "wall_s": wall, "real_time_factor": n_ticks * dt / wall,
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
        (log_dir / "timing.json").write_text(json.dumps(out, indent=2) + "\n")
        np.savez(log_dir / "loop.npz", period_s=np.asarray(periods), update_s=np.asarray(t_upd),
                 torque_s=np.asarray(t_tor), q=np.asarray(qs))
    return out
