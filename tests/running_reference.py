"""The running metrics (metrics.Running) against summarize of the same record: the check that
tests/sim/test_streaming.py and the tests that build records (the paper's experiments, the MJX
plant) share."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.sim import metrics

#: the sums over updates: Running adds in time order, summarize in XLA's (float64 rounding, ~1e-16 a term)
SUMS = ("tracking_error_integral", "contact_time")
SUM_RTOL = 1e-12
T_ERG, TOL, THR = 0.01, 0.05, 0.02


def assert_running_equals_summarize(got: dict, want: dict, where: str = "") -> None:
    """``got`` (Running's metrics) equal to ``want`` (as_running of summarize): the same names,
    dtypes and shapes, every value bit for bit (NaN where NaN) but the sums, within SUM_RTOL."""
    assert sorted(got) == sorted(want), f"{where}: {sorted(set(got) ^ set(want))}"
    for name in want:
        g, w = np.asarray(got[name]), np.asarray(want[name])
        assert (g.dtype, g.shape) == (w.dtype, w.shape), f"{where} {name}: {g.dtype}{g.shape} vs {w.dtype}{w.shape}"
        if name in SUMS:
            np.testing.assert_allclose(g, w, rtol=SUM_RTOL, atol=0, err_msg=f"{where} {name}")
        else:
            np.testing.assert_array_equal(g, w, err_msg=f"{where} {name}")


@functools.partial(jax.jit, static_argnames=("tolerance", "t_erg", "threshold"))
def both(rec, starts, body_mass, energy_limit, tolerance=TOL, t_erg=T_ERG, threshold=THR):
    """(Running folded over ``rec``, as_running(summarize(rec))): one program per record shape."""
    running = metrics.Running(starts, tolerance, t_erg, body_mass, energy_limit, threshold)
    want = metrics.as_running(metrics.summarize(rec, starts, tolerance, t_erg, body_mass, energy_limit, threshold))
    return running.of_record(rec), want


def check_record(rec, starts, body_mass=None, energy_limit=None, tolerance=TOL, t_erg=T_ERG, threshold=THR,
                 where=""):
    """Running against summarize on one record (what the tests that build records call)."""
    k = rec.contact_speed.shape[-1]
    inf = np.full(k, np.inf)
    got, want = both(rec, jnp.asarray(starts), jnp.asarray(inf if body_mass is None else body_mass, rec.q.dtype),
                     jnp.asarray(inf if energy_limit is None else energy_limit, rec.q.dtype), tolerance, t_erg,
                     threshold)
    assert_running_equals_summarize(got, want, where)
    return got
