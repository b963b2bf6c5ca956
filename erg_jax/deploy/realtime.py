"""The 1 kHz torque loop and the 100 Hz ERG beside it, as a robot runs them.

A robot's driver (libfranka) calls a torque callback every 1 ms and stops the
robot if it is late. The ERG update takes about a millisecond on a CPU, so it
must not run inside that callback. :class:`TwoRate` splits the two rates:

- the torque path (:meth:`TwoRate.torque`, called every tick) publishes the
  measured state, reads the applied reference and returns PD+g. It takes no
  lock and never waits for the ERG: both hand-overs are single-slot publishes
  of immutable objects (one attribute assignment, atomic in CPython).
- the ERG thread runs ``Controller.update`` for update k on the state of tick
  k·substeps (the freshest it can get) and publishes the result.
- the result of update k is applied from tick (k + 1)·substeps on: one ERG
  period between the state read and q_v applied, a fixed delay the evaluator
  models exactly (``RolloutShape.erg_delay = 1``). An update that is not ready
  by then is *late*: the torque path holds the previous reference (as the law
  allows: a held q_v is an admissible reference), counts it and applies the late
  result at the next period's start.

Modes (``mode=``):

- ``"thread"`` (default): as above; never waits.
- ``"process"``: as ``"thread"``, but the ERG runs in a child process (its own
  interpreter, its own GIL) and the two hand over through shared memory with a
  sequence lock, neither waiting on the other (:mod:`erg_jax.deploy.erg_process`).
  Needs a real :class:`~erg_jax.deploy.controller.Controller` (the child builds its
  own from ``ctl.settings`` and compiles it before the loop starts).
- ``"inline"``: the old single-thread loop: the update runs inside the tick at
  each period's start and is applied at once (``erg_delay = 0``); an update
  longer than a tick overruns it. Kept for comparison.
- ``"deterministic"``: as ``"thread"``, but the ERG reads exactly the state of
  its period's first tick and the torque path *waits* at a period's start until
  the previous update is there: the delay is exactly one period whatever the
  machine's load. For tests against the evaluator, not for a robot.

CPython's GIL: JAX releases it while XLA runs, but the Python around a jitted
call holds it, and a thread that wants it back waits up to
``sys.getswitchinterval()`` (5 ms by default) for the holder to let go. While a
:class:`TwoRate` runs threaded, the switch interval is lowered to
``switch_interval`` (default 0.1 ms) and restored afterwards.

:func:`erg_jax.deploy.drive.drive` runs a plant at its period in wall-clock time
through a :class:`TwoRate` and logs what it achieved (``erg-jax drive``); ``erg-jax
franka`` runs the same :class:`TwoRate` in libfranka's loop (:mod:`erg_jax.deploy.franka`).
The statistics of a run are :mod:`erg_jax.deploy.timing`'s, the threads' scheduling
:mod:`erg_jax.deploy.scheduling`'s.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from erg_jax.deploy import scheduling, timing
from erg_jax.deploy.erg_process import ErgProcess
from erg_jax.errors import InputError

__all__ = ["TwoRate", "MODES"]

MODES = ("thread", "process", "inline", "deterministic")
_POLL_S = 1e-4  # the ERG thread's poll while it waits for its period's state


@dataclasses.dataclass(frozen=True)
class _Sample:
    """What the torque path publishes every tick (never changed afterwards)."""

    tick: int
    t: float  # s, perf_counter at the read
    q: np.ndarray  # (7,) rad
    qd: np.ndarray  # (7,) rad/s


@dataclasses.dataclass(frozen=True)
class _Applied:
    """What the ERG thread (or process) publishes after each update (never changed afterwards)."""

    k: int  # the update (the period whose state it read)
    q_v: np.ndarray  # (7,) rad, float64
    tick: int  # the tick of the state it was computed from
    t_read: float  # s, perf_counter of that state's read
    t_done: float  # s, perf_counter when published


class TwoRate:
    """PD+g at every tick and the ERG beside it (see the module docstring).

    ctl: a :class:`~erg_jax.deploy.controller.Controller`.
    references: what ``ctl.update`` gets at update k (a (7,) joint vector or a pose), one
      per update; after the last, the last is held.
    obstacles: the obstacles at update k (as ``ctl.update`` takes them), one per update
      (a single entry: static); the last is held.
    substeps: ticks per ERG update (10: 1 kHz ticks, 100 Hz ERG).
    mode: one of :data:`MODES`.
    gravity: False: the torque leaves g(q) to the robot (libfranka).
    switch_interval: s, ``sys.setswitchinterval`` while threaded (``None``: leave it).
    erg_priority: the ERG thread's scheduling: None inherits the starting thread's, 0 is
      the OS's normal (SCHED_OTHER), 1..99 SCHED_FIFO at that priority (below the
      torque thread's: the torque path must win a core, but an ERG thread that holds the
      GIL must not be pushed off its core by other programs either).

    Attributes: ``switch_interval`` and ``erg_priority`` as given; after ``stop``, the
    logs ``tick_*`` (one entry per tick), ``upd_*`` (one per update), ``late``, ``skipped``.

    Use: ``start(q0, qd0)``, then ``torque(i, q, qd)`` at ticks i = 0, 1, ... with the
    state measured at that tick, then ``stop()`` (also on an error) and ``summary()``.
    """

    def __init__(self, ctl, references: Sequence, obstacles: Sequence, substeps: int, mode: str = "thread",
                 gravity: bool = True, switch_interval: float | None = 1e-4, erg_priority: int | None = None):
        if mode not in MODES:
            raise InputError("mode", mode, f"allowed: {', '.join(MODES)}")
        if erg_priority is not None and not (isinstance(erg_priority, int) and 0 <= erg_priority <= 99):
            raise InputError("erg_priority", erg_priority, "must be None (inherit), 0 (normal) or a SCHED_FIFO "
                             "priority 1..99")
        if not (isinstance(substeps, int) and not isinstance(substeps, bool) and substeps >= 1):
            raise InputError("substeps", substeps, "must be an integer ≥ 1 (plant ticks per ERG update)")
        if not (len(references) and len(obstacles)):
            raise InputError("references, obstacles", (len(references), len(obstacles)),
                             "need at least one entry each (one per ERG update)")
        if switch_interval is not None and not (0 < switch_interval <= 0.01):
            raise InputError("switch_interval", switch_interval, "must be in (0, 0.01] s, or None (leave it)")
        self.ctl, self.substeps, self.mode, self.gravity = ctl, substeps, mode, gravity
        self._references, self._obstacles = list(references), list(obstacles)
        self.switch_interval, self.erg_priority = switch_interval, erg_priority
        self._old_switch = None
        self._thread: threading.Thread | None = None
        self._running = False
        self.error: BaseException | None = None  # what stopped the ERG thread

    def ref_at(self, k: int):
        return self._references[min(k, len(self._references) - 1)]

    def obs_at(self, k: int):
        return self._obstacles[min(k, len(self._obstacles) - 1)]

    # ---------------------------------------------------------------- set up
    def warm_up(self, q0, qd0) -> None:
        """Compile the update (and the torque's first call) outside the timed loop."""
        q0, qd0 = np.asarray(q0, np.float64), np.asarray(qd0, np.float64)
        self.ctl.reset(q0)
        if self.mode != "process":  # the child process compiles its own
            self.ctl.update(q0, qd0, self.ref_at(0), self.obs_at(0))
        self.ctl.torque(q0, qd0, gravity=self.gravity)
        self.ctl.reset(q0)

    def start(self, q0, qd0) -> None:
        """Reset the controller to the measured q0 (7,) rad, qd0 (7,) rad/s (q_v = q0
        until the first update is applied) and start the ERG thread (threaded modes)."""
        q0, qd0 = np.asarray(q0, np.float64), np.asarray(qd0, np.float64)
        self.ctl.reset(q0)
        now = time.perf_counter()
        self._applied = _Applied(-1, q0.copy(), 0, now, now)  # the torque path's current reference
        self._published = self._applied  # the ERG thread's single slot
        self._latest = _Sample(-1, now, q0, qd0)  # the torque path's single slot
        self._k_tick = -1  # the period of the torque path's last tick
        self._boundary: dict[int, _Sample] = {}  # deterministic: the state of each period's first tick
        # torque-path log, one entry per tick (list.append is atomic; read after stop)
        self.tick_start, self.tick_torque, self.tick_age, self.tick_k = [], [], [], []
        self.waits, self.wait_s = 0, 0.0
        self.late = []  # updates not ready at the start of the period they were due in
        # ERG log, one entry per update
        self.upd_k, self.upd_tick, self.upd_read, self.upd_begin, self.upd_done, self.upd_q = [], [], [], [], [], []
        self.skipped = 0  # periods the ERG thread had no time for (a newer state was there)
        self.error = None
        self._proc = None
        if self.mode == "inline":
            return
        if self.mode == "process":
            self._proc = ErgProcess(self.ctl, self._references, self._obstacles, self.substeps, self.erg_priority,
                                    q0, qd0, _POLL_S)
            now = time.perf_counter()  # the child compiled meanwhile: the start reference is as old as the loop
            self._applied = _Applied(-1, q0.copy(), 0, now, now)
            return
        if self.switch_interval is not None:
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval)
        self._running = True
        self._thread = threading.Thread(target=self._erg_loop, name="erg-jax ERG", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the ERG thread after its current update; restore the switch interval.
        Re-raises an error that stopped the ERG thread. Idempotent."""
        self._running = False
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if getattr(self, "_proc", None) is not None:
            proc, self._proc = self._proc, None
            log, error = proc.stop()
            for name, values in log.items():
                getattr(self, name).extend(values)
            self.skipped = proc.skipped
            if error is not None and self.error is None:
                self.error = RuntimeError(f"the ERG process failed:\n{error}")
        if self._old_switch is not None:
            sys.setswitchinterval(self._old_switch)
            self._old_switch = None
        if self.error is not None:
            raise self.error

    # ---------------------------------------------------------------- the torque path
    def torque(self, i: int, q, qd) -> np.ndarray:
        """The 1 kHz callback: (7,) N·m at tick i from the state measured at that tick,
        q (7,) rad, qd (7,) rad/s (float64 numpy arrays, not changed afterwards)."""
        t = time.perf_counter()
        self.tick_start.append(t)
        k = i // self.substeps
        if k > self._k_tick:  # a period's first tick (a robot may skip ticks: by the index, not i % substeps)
            self._k_tick = k
            if self.mode == "inline":
                t0 = time.perf_counter()
                q_v = self.ctl.update(q, qd, self.ref_at(k), self.obs_at(k))
                t1 = time.perf_counter()
                self._log_update(k, i, t, t0, t1, q)
                self._applied = _Applied(k, np.asarray(q_v, np.float64), i, t, t1)
            else:
                if self.mode == "deterministic":
                    self._boundary[k] = _Sample(i, t, q, qd)
                    t0 = time.perf_counter()
                    while self._published.k < k - 1 and self.error is None:
                        self.waits += 1
                        time.sleep(2e-5)
                    self.wait_s += time.perf_counter() - t0
                new = _Applied(*self._proc.result()) if self._proc is not None else self._published
                if new.k < k - 1:
                    self.late.append(k - 1)
                if new.k > self._applied.k:
                    self._applied = new
        if self._proc is not None:
            self._proc.publish(i, t, q, qd)
            if self._proc.failed():
                self.error = RuntimeError("the ERG process failed (its error follows when the loop stops)")
        else:
            self._latest = _Sample(i, t, q, qd)
        if self.error is not None:
            raise RuntimeError("the ERG thread stopped; the torque loop stops with it") from self.error
        applied = self._applied
        tau = self.ctl.torque(q, qd, q_v=applied.q_v, gravity=self.gravity)
        self.tick_age.append(t - applied.t_read)
        self.tick_k.append(applied.k)
        self.tick_torque.append(time.perf_counter() - t)
        return tau

    # ---------------------------------------------------------------- the ERG thread
    def _log_update(self, k, tick, t_read, t0, t1, q):
        self.upd_k.append(k)
        self.upd_tick.append(tick)
        self.upd_read.append(t_read)
        self.upd_begin.append(t0)
        self.upd_done.append(t1)
        self.upd_q.append(np.asarray(q))

    def _erg_loop(self) -> None:
        try:
            scheduling.set_policy(self.erg_priority)  # Linux: this thread only
            k = 0
            while self._running:
                want = k * self.substeps
                if self.mode == "deterministic":
                    while self._running and k not in self._boundary:
                        time.sleep(_POLL_S)
                    if not self._running:
                        break
                    s = self._boundary.pop(k)
                else:
                    s = self._latest
                    while self._running and s.tick < want:
                        time.sleep(_POLL_S)
                        s = self._latest
                    if not self._running:
                        break
                    if s.tick >= want + self.substeps:  # no time was left for period k
                        self.skipped += s.tick // self.substeps - k
                        k = s.tick // self.substeps
                t0 = time.perf_counter()
                q_v = self.ctl.update(s.q, s.qd, self.ref_at(k), self.obs_at(k))
                q_v = np.array(q_v, np.float64)
                t1 = time.perf_counter()
                self._log_update(k, s.tick, s.t, t0, t1, s.q)
                self._published = _Applied(k, q_v, s.tick, s.t, t1)
                k += 1
        except BaseException as e:  # noqa: BLE001 (handed to the torque path, re-raised by stop())
            self.error = e

    # ---------------------------------------------------------------- what happened
    def summary(self) -> dict:
        """Counts and percentiles of the run so far (after ``stop``)."""
        age = np.asarray(self.tick_age) * 1e3
        lat = (np.asarray(self.upd_done) - np.asarray(self.upd_read)) * 1e3
        comp = (np.asarray(self.upd_done) - np.asarray(self.upd_begin)) * 1e3
        stale = int(np.sum(np.asarray(self.upd_tick) != np.asarray(self.upd_k) * self.substeps))
        return {
            "mode": self.mode, "updates": len(self.upd_k), "late_updates": len(self.late),
            "skipped_updates": self.skipped, "stale_reads": stale,
            "deterministic_waits_s": self.wait_s,
            "update_ms": timing.percentiles(comp), "update_latency_ms": timing.percentiles(lat),
            "reference_age_ms": timing.percentiles(age),
            "reference_age_histogram": timing.histogram_ms(age), "update_latency_histogram": timing.histogram_ms(lat),
            "torque_us": {k: v * 1e3 for k, v in timing.percentiles(np.asarray(self.tick_torque) * 1e3).items()},
        }
