"""The ERG in a child process, handed over to the torque loop through shared memory.

:class:`~erg_jax.deploy.realtime.TwoRate`'s ``mode="process"``: the child (its own
interpreter, its own GIL) builds and compiles its own controller from the parent's
settings, then runs update k on the state of tick k·substeps (or the freshest after
it) until the parent clears its running flag. The two ends share a few float64 slots
and hand over through a sequence lock: the writer makes a slot's counter odd while it
writes and even when done; a reader copies the slot and retries if the counter was odd
or changed. No lock, and neither side waits on the other (a retry lasts as long as the
writer's copy: a few µs).
"""

from __future__ import annotations

import time

import numpy as np

from erg_jax.deploy import scheduling

__all__ = ["ErgProcess"]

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


class ErgProcess:
    """The parent's end of an ERG child process; started (and its controller compiled)
    when built.

    ctl: the parent's :class:`~erg_jax.deploy.controller.Controller` (the child builds
      its own from ``ctl.settings``, its dtype, prediction form, solver and ``prediction``).
    references, obstacles, substeps: as :class:`~erg_jax.deploy.realtime.TwoRate` takes them.
    erg_priority: the child's scheduling (:func:`erg_jax.deploy.scheduling.set_policy`).
    q0, qd0: (7,) rad, rad/s, the state before the first tick.
    poll_s: s, the child's sleep while it waits for its period's state.
    timeout_s: s, how long the child may take to start and compile.

    Raises a RuntimeError with the child's error if it does not start.
    """

    def __init__(self, ctl, references, obstacles, substeps, erg_priority, q0, qd0, poll_s: float,
                 timeout_s: float = 600.0):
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
            self._shm.name, ctl.settings, dtype, ctl.structure.prediction_form, ctl.structure.solver,
            getattr(ctl, "prediction", "jax"),
            list(references), list(obstacles), substeps, erg_priority, poll_s, child))
        self._p.start()
        self.skipped = 0  # periods the child had no time for (known after stop)
        deadline = time.perf_counter() + timeout_s
        while self.buf[_F + 1] == 0.0:  # the child compiles its controller first
            if self.buf[_F + 2] != 0.0 or not self._p.is_alive() or time.perf_counter() > deadline:
                _, error = self.stop()
                raise RuntimeError(f"the ERG process did not start:\n{error}")
            time.sleep(0.01)

    def publish(self, i, t, q, qd) -> None:
        """Hand the child the state of tick ``i`` read at ``t`` (perf_counter s)."""
        _write(self.buf, _S, np.concatenate([[float(i), t], q, qd]))

    def result(self) -> tuple[int, np.ndarray, int, float, float]:
        """The child's latest result: (its update k, q_v (7,) rad, the tick of the state
        it read, that state's read time, the time it was published), perf_counter s."""
        r = _read(self.buf, _R, 11)
        return int(r[0]), r[4:11], int(r[1]), float(r[2]), float(r[3])

    def failed(self) -> bool:
        """Whether the child stopped on an error (its text comes with :meth:`stop`)."""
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


def _erg_child(shm_name, settings, dtype, prediction_form, solver, prediction, references, obstacles, substeps,
               erg_priority, poll_s, conn):
    """The ERG process: compile, then update k on the state of tick k·substeps (or the
    freshest after it), publish, until the parent clears the running flag."""
    import traceback
    from multiprocessing import shared_memory

    scheduling.synchronous_cpu_dispatch()
    shm = shared_memory.SharedMemory(name=shm_name)
    buf = np.ndarray((_SLOTS,), np.float64, buffer=shm.buf)
    log = {k: [] for k in ("upd_k", "upd_tick", "upd_read", "upd_begin", "upd_done", "upd_q")}
    error, skipped = None, 0
    try:
        scheduling.set_policy(erg_priority)
        from erg_jax.deploy.controller import Controller

        ctl = Controller(settings, dtype, prediction_form=prediction_form, prediction=prediction, solver=solver)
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
                time.sleep(poll_s)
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
