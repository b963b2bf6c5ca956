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
  sequence lock (a counter made odd while a slot is written; a reader copies the
  slot and retries if the counter was odd or changed: no lock, no waiting on
  the writer). Needs a real :class:`~erg_jax.deploy.controller.Controller` (the
  child builds its own from ``ctl.settings`` and compiles it before the loop
  starts).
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

``drive`` runs a plant at its period in wall-clock time through a
:class:`TwoRate` and logs what it achieved (``erg-jax drive``; ``erg-jax franka``
runs the same :class:`TwoRate` in libfranka's loop, :mod:`erg_jax.deploy.franka`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from erg_jax import files
from erg_jax.errors import InputError

__all__ = ["drive", "TwoRate", "MODES", "AGE_BINS_MS", "overrun_attribution", "rate_test", "sleep_until",
           "synchronous_cpu_dispatch", "cpu_dispatch", "format_summary"]

MODES = ("thread", "process", "inline", "deterministic")
#: Edges (ms) of the histograms of reference age and update latency in the drive log;
#: the last bin holds everything above its lower edge.
AGE_BINS_MS = tuple(float(x) for x in range(0, 41)) + (60.0, 100.0, float("inf"))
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
    """What the ERG thread publishes after each update (never changed afterwards)."""

    k: int  # the update (the period whose state it read)
    q_v: np.ndarray  # (7,) rad, float64
    tick: int  # the tick of the state it was computed from
    t_read: float  # s, perf_counter of that state's read
    t_done: float  # s, perf_counter when published


_dispatch = {"set_in_time": None}


def synchronous_cpu_dispatch() -> bool:
    """Ask JAX to run each CPU computation on the thread that calls it. Call it before
    JAX's first computation (the CPU client reads it when it starts); returns whether it
    was in time.

    Why: with JAX's default asynchronous CPU dispatch, the computations of both threads
    queue on XLA's shared worker threads (at the OS's normal priority), so the torque
    loop's jitted plant step waits behind an ERG update: measured on this project's
    2-core CPU, plant step p99 4 ms threaded against 0.4 ms inline. Inline dispatch also
    runs the update at the ERG thread's own priority. (On a robot the torque path calls
    no JAX at all.)
    """
    import jax
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        _dispatch["set_in_time"] = False
        return False
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    _dispatch["set_in_time"] = True
    return True


def cpu_dispatch() -> str:
    """How JAX dispatches CPU computations in this process, as the drive log records it:
    "calling thread", "asynchronous" or "asynchronous (asked too late)"."""
    if _dispatch["set_in_time"]:
        return "calling thread"
    return "asynchronous (asked too late)" if _dispatch["set_in_time"] is False else "asynchronous"


def sleep_until(deadline: float, spin_s: float = 2e-4) -> None:
    """Sleep to ``deadline`` (perf_counter s): ``time.sleep`` to ``spin_s`` before it,
    then spin (``time.sleep`` alone wakes up to ~0.1 ms late)."""
    rest = deadline - time.perf_counter() - spin_s
    if rest > 0:
        time.sleep(rest)
    while time.perf_counter() < deadline:
        pass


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
        self._switch, self._erg_priority = switch_interval, erg_priority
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
            self._proc = _ErgProcess(self.ctl, self._references, self._obstacles, self.substeps, self._erg_priority,
                                     q0, qd0)
            now = time.perf_counter()  # the child compiled meanwhile: the start reference is as old as the loop
            self._applied = _Applied(-1, q0.copy(), 0, now, now)
            return
        if self._switch is not None:
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(self._switch)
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
                new = self._proc.result() if self._proc is not None else self._published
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
            if self._erg_priority == 0:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # Linux: this thread only
            elif self._erg_priority is not None:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._erg_priority))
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
            "update_ms": _pct(comp), "update_latency_ms": _pct(lat), "reference_age_ms": _pct(age),
            "reference_age_histogram": _hist(age), "update_latency_histogram": _hist(lat),
            "torque_us": {k: v * 1e3 for k, v in _pct(np.asarray(self.tick_torque) * 1e3).items()},
        }


# --------------------------------------------------------------------------- the ERG in a process
# shared float64 slots: state [seq, tick, t, q(7), qd(7)], result [seq, k, tick, t_read, t_done, q_v(7)],
# flags [running, ready, failed]
_S, _R, _F = 0, 17, 29
_SLOTS = 32


def _write(buf, at, values) -> None:
    """Seqlock write of ``values`` after the counter at ``buf[at]`` (one writer per slot)."""
    buf[at] += 1.0  # odd: being written
    buf[at + 1: at + 1 + len(values)] = values
    buf[at] += 1.0  # even: done


def _read(buf, at, n):
    """Seqlock read of the ``n`` values after ``buf[at]``: a consistent copy, retried while
    the writer is inside (a few µs at most: it never blocks on anything)."""
    while True:
        s1 = buf[at]
        if s1 % 2 == 0:
            out = buf[at + 1: at + 1 + n].copy()
            if buf[at] == s1:
                return out


class _ErgProcess:
    """The parent's end of an ERG child process (:func:`_erg_child`)."""

    def __init__(self, ctl, references, obstacles, substeps, erg_priority, q0, qd0, timeout_s: float = 600.0):
        import multiprocessing as mp
        from multiprocessing import shared_memory

        self._shm = shared_memory.SharedMemory(create=True, size=_SLOTS * 8)
        self.buf = np.ndarray((_SLOTS,), np.float64, buffer=self._shm.buf)
        self.buf[:] = 0.0
        now = time.perf_counter()
        _write(self.buf, _S, np.concatenate([[-1.0, now], q0, qd0]))
        _write(self.buf, _R, np.concatenate([[-1.0, 0.0, now, now], q0]))
        self.buf[_F] = 1.0  # running
        dtype = "float64" if ctl.np_dtype == np.float64 else "float32"
        ctx = mp.get_context("spawn")  # not fork: JAX's threads do not survive a fork
        self._conn, child = ctx.Pipe()
        self._p = ctx.Process(target=_erg_child, name="erg-jax ERG", daemon=True, args=(
            self._shm.name, ctl.settings, dtype, ctl.structure.margins_in_scan, getattr(ctl, "prediction", "jax"),
            list(references), list(obstacles), substeps, erg_priority, child))
        self._p.start()
        self.skipped = 0
        deadline = time.perf_counter() + timeout_s
        while self.buf[_F + 1] == 0.0:  # the child compiles its controller first
            if self.buf[_F + 2] != 0.0 or not self._p.is_alive() or time.perf_counter() > deadline:
                _, error = self.stop()
                raise RuntimeError(f"the ERG process did not start:\n{error}")
            time.sleep(0.01)

    def publish(self, i, t, q, qd) -> None:
        _write(self.buf, _S, np.concatenate([[float(i), t], q, qd]))

    def result(self) -> _Applied:
        r = _read(self.buf, _R, 11)
        return _Applied(int(r[0]), r[4:11], int(r[1]), float(r[2]), float(r[3]))

    def failed(self) -> bool:
        return self.buf[_F + 2] != 0.0

    def stop(self):
        """Stop the child; (its log, its error text or None)."""
        self.buf[_F] = 0.0
        log, error = {}, None
        try:
            if self._conn.poll(30.0):
                log, error, self.skipped = self._conn.recv()
        except (EOFError, OSError):
            error = "the ERG process ended without a word"
        self._p.join(10.0)
        if self._p.is_alive():
            self._p.terminate()
            self._p.join()
        self.buf = None
        self._shm.close()
        self._shm.unlink()
        return log, error


def _erg_child(shm_name, settings, dtype, margins_in_scan, prediction, references, obstacles, substeps, erg_priority,
               conn):
    """The ERG process: compile, then update k on the state of tick k·substeps (or the
    freshest after it), publish, until the parent clears the running flag."""
    import traceback
    from multiprocessing import shared_memory

    synchronous_cpu_dispatch()
    shm = shared_memory.SharedMemory(name=shm_name)
    buf = np.ndarray((_SLOTS,), np.float64, buffer=shm.buf)
    log = {k: [] for k in ("upd_k", "upd_tick", "upd_read", "upd_begin", "upd_done", "upd_q")}
    error, skipped = None, 0
    try:
        if erg_priority == 0:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        elif erg_priority is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(erg_priority))
        from erg_jax.deploy.controller import Controller

        ctl = Controller(settings, dtype, margins_in_scan=margins_in_scan, prediction=prediction)
        ref_at = lambda k: references[min(k, len(references) - 1)]  # noqa: E731
        obs_at = lambda k: obstacles[min(k, len(obstacles) - 1)]  # noqa: E731
        s = _read(buf, _S, 16)
        ctl.reset(s[2:9])
        ctl.update(s[2:9], s[9:16], ref_at(0), obs_at(0))  # compile
        ctl.reset(s[2:9])
        buf[_F + 1] = 1.0  # ready
        k = 0
        while buf[_F] != 0.0:
            want = k * substeps
            s = _read(buf, _S, 16)
            while buf[_F] != 0.0 and s[0] < want:
                time.sleep(_POLL_S)
                s = _read(buf, _S, 16)
            if buf[_F] == 0.0:
                break
            tick = int(s[0])
            if tick >= want + substeps:
                skipped += tick // substeps - k
                k = tick // substeps
            t0 = time.perf_counter()
            q_v = np.array(ctl.update(s[2:9], s[9:16], ref_at(k), obs_at(k)), np.float64)
            t1 = time.perf_counter()
            _write(buf, _R, np.concatenate([[float(k), float(tick), s[1], t1], q_v]))
            for name, v in zip(log, (k, tick, float(s[1]), t0, t1, s[2:9].copy())):
                log[name].append(v)
            k += 1
    except BaseException:  # noqa: BLE001 (reported to the parent)
        error = traceback.format_exc()
        buf[_F + 2] = 1.0
    finally:
        del buf
        try:
            conn.send((log, error, skipped))
        finally:
            shm.close()


def _pct(a_ms) -> dict:
    a = np.asarray(a_ms, np.float64)
    if a.size == 0:
        return {"median": None, "p99": None, "p999": None, "max": None}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "p999": float(np.percentile(a, 99.9)), "max": float(a.max())}


def _hist(a_ms) -> dict:
    """Counts per bin of :data:`AGE_BINS_MS`: ``{"edges_ms": [...], "counts": [...]}``
    (bin j holds edges[j] ≤ x < edges[j+1])."""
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
    each tick's work (``getrusage(RUSAGE_THREAD).ru_nivcsw``). An ERG in another process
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


def _realtime_priority(priority):
    """SCHED_FIFO at ``priority`` for the calling thread; returns what to restore."""
    if priority is None:
        return None
    if not (isinstance(priority, int) and 1 <= priority <= 99):
        raise InputError("priority", priority, "must be a SCHED_FIFO priority, an integer in 1..99, or None")
    if not hasattr(os, "sched_setscheduler"):
        raise InputError("priority", priority, "needs os.sched_setscheduler (Linux)")
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise InputError("priority", priority, "refused by the OS: SCHED_FIFO needs CAP_SYS_NICE or an "
                         "rtprio limit (ulimit -r); leave it out to run without") from None
    return old


def _restore_priority(old) -> None:
    if old is not None:
        os.sched_setscheduler(0, old[0], old[1])


def _involuntary_switches():
    """A function returning the calling thread's involuntary context switches so far
    (Linux's ``RUSAGE_THREAD``, ~1 µs a call), or None where the OS has no per-thread count."""
    import resource

    who = getattr(resource, "RUSAGE_THREAD", None)
    return None if who is None else (lambda: resource.getrusage(who).ru_nivcsw)


def cpu_steal_s() -> float | None:
    """CPU time the hypervisor gave to others while this machine's CPUs wanted it, summed
    over CPUs since boot (``steal`` of /proc/stat), s; None where it cannot be read."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK") if fields[0] == "cpu" and len(fields) > 8 else None
    except (OSError, ValueError, IndexError):
        return None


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
    nsw = _involuntary_switches()
    old_policy = _realtime_priority(priority)
    loop.start(q0, qd0)
    steal0 = cpu_steal_s()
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
            sleep_until(deadline)
            deadline += dt
            now = time.perf_counter()
            periods[i] = now - last
            last = now
    finally:
        try:
            loop.stop()
        finally:
            _restore_priority(old_policy)
    wall = time.perf_counter() - start
    steal1 = cpu_steal_s()
    s = loop.summary()
    upd_tick = (np.arange(n_ticks) % substeps == 0) if mode == "inline" else None
    att = overrun_attribution(loop.tick_start, ends, deadlines, loop.upd_begin, loop.upd_done, dt, upd_tick,
                              shares_gil=mode != "process", switched=switched if nsw else None)
    out = {
        "mode": mode, "prediction": getattr(ctl, "prediction", None), "ticks": n_ticks, "updates": s["updates"],
        "tick_s": dt, "wall_s": wall,
        "real_time_factor": n_ticks * dt / wall, **att, "overrun_fraction": att["overruns"] / n_ticks,
        "late_updates": s["late_updates"], "skipped_updates": s["skipped_updates"], "stale_reads": s["stale_reads"],
        "period_ms": _pct(periods * 1e3), "tick_work_ms": _pct((ends - np.asarray(loop.tick_start)) * 1e3),
        "update_ms": s["update_ms"], "update_latency_ms": s["update_latency_ms"],
        "reference_age_ms": s["reference_age_ms"], "torque_us": s["torque_us"],
        "reference_age_histogram": s["reference_age_histogram"],
        "update_latency_histogram": s["update_latency_histogram"],
        "switch_interval_s": sys.getswitchinterval() if mode == "inline" or loop._switch is None else loop._switch,
        "cpu_dispatch": cpu_dispatch(), "torque_thread_priority": priority, "erg_thread_priority": loop._erg_priority,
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
    """The drive summary as the command prints it."""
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
