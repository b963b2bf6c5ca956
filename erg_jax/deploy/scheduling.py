"""Who gets a CPU when: the real-time loop's scheduling, and the OS's account of it.

- :func:`set_fifo` / :func:`restore_priority`: SCHED_FIFO for the calling thread (the
  torque loop, as libfranka's ``RealtimeConfig.kEnforce`` gives its control thread),
  and back; :func:`set_policy` for the ERG thread or process (inherit, normal or FIFO);
  :func:`fifo_allowed` asks the OS whether it would grant SCHED_FIFO at all.
- :func:`synchronous_cpu_dispatch` / :func:`cpu_dispatch`: JAX's CPU computations run
  on the thread that calls them (at that thread's priority), and how this process does.
- :func:`involuntary_switches` and :func:`cpu_steal_s`: the kernel's and the
  hypervisor's counts of time taken from the loop, which the drive log attributes
  overruns by (:func:`erg_jax.deploy.timing.overrun_attribution`).
- :func:`sleep_until`: a wake-up at a deadline, to a few µs.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from erg_jax.errors import InputError

__all__ = ["set_fifo", "restore_priority", "set_policy", "fifo_allowed", "synchronous_cpu_dispatch", "cpu_dispatch",
           "involuntary_switches", "cpu_steal_s", "sleep_until"]


# --------------------------------------------------------------------------- priority
def set_fifo(priority: int | None):
    """SCHED_FIFO at ``priority`` (1..99) for the calling thread; None leaves it.

    Returns what :func:`restore_priority` takes to undo it (None for None). Raises an
    InputError naming ``priority`` if it is out of range, the OS has no
    ``sched_setscheduler`` (not Linux) or refuses (no CAP_SYS_NICE, no rtprio limit).
    """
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


def restore_priority(old) -> None:
    """Undo :func:`set_fifo` on the calling thread: ``old`` is what it returned (its
    first two entries, the policy and its parameters; None: nothing to undo)."""
    if old is not None:
        os.sched_setscheduler(0, old[0], old[1])


def set_policy(priority: int | None) -> None:
    """The calling thread's scheduling as the ERG takes it: None inherits (nothing
    changes), 0 is the OS's normal (SCHED_OTHER), 1..99 SCHED_FIFO at that priority
    (Linux: this thread only). Validated by the caller (:class:`~erg_jax.deploy.realtime.TwoRate`)."""
    if priority == 0:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    elif priority is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def fifo_allowed(priority: int) -> bool:
    """Whether the OS grants the calling thread SCHED_FIFO at ``priority`` (tried, then
    undone): False where it refuses or has no ``sched_setscheduler``."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return False
    os.sched_setscheduler(0, old[0], old[1])
    return True


# --------------------------------------------------------------------------- JAX's CPU dispatch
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


# --------------------------------------------------------------------------- time taken from the loop
def involuntary_switches() -> Callable[[], int] | None:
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


# --------------------------------------------------------------------------- waking up on time
def sleep_until(deadline: float, spin_s: float = 2e-4) -> None:
    """Sleep to ``deadline`` (perf_counter s): ``time.sleep`` to ``spin_s`` before it,
    then spin (``time.sleep`` alone wakes up to ~0.1 ms late)."""
    rest = deadline - time.perf_counter() - spin_s
    if rest > 0:
        time.sleep(rest)
    while time.perf_counter() < deadline:
        pass
