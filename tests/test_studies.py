"""Wilson intervals against a reference computation; the obstacle-motion DSM study."""

import math

import numpy as np
import pytest

from erg_jax.app import studies


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (21, 32), (500, 1000)])
def test_wilson_interval_matches_reference(k, n):
    # reference: the closed form of Wilson (1927), written out independently
    z = 1.959963984540054
    p = k / n
    centre = (2 * n * p + z * z) / (2 * (n + z * z))
    half = z / (n + z * z) * math.sqrt(n * p * (1 - p) + z * z / 4)
    lo, hi = studies.wilson(k, n)
    assert lo == pytest.approx(max(0.0, centre - half), abs=1e-12)
    assert hi == pytest.approx(min(1.0, centre + half), abs=1e-12)
    assert lo <= p <= hi


def test_wilson_known_value():
    # 21 of 32: 0.4831 .. 0.7959 (computed by hand from the formula)
    lo, hi = studies.wilson(21, 32)
    assert (round(lo, 4), round(hi, 4)) == (0.4831, 0.7959)


def test_velocity_dsm_gives_fewer_or_softer_contacts_on_fast_intrusions():
    """Issue 3: fewer *or* softer, on the README's 64 seeded intrusions. (With 16 of
    them neither variant has a single robot-moving contact: no difference to see.)"""
    table = studies.obstacle_motion(n=64, seed=0)["variants"]
    static, velocity = table["static"], table["velocity"]
    assert static["contact_rollouts"] > 0, "the intrusions must be fast enough to force contacts"
    fewer = velocity["contact_rollouts"] < static["contact_rollouts"]
    softer = (
        velocity["robot_moving_contact_rollouts"] <= static["robot_moving_contact_rollouts"]
        and velocity["energy_ratio_max"] < static["energy_ratio_max"]
    )
    assert fewer or softer, table
    assert not static["nonfinite"] and not velocity["nonfinite"]
