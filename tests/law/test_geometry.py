"""Closest points against brute-force dense sampling, degenerate and parallel cases included."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from erg_jax.law import geometry

N_SAMPLES = 801  # per segment: spacing 1/800 of its length


def _brute_segment_segment(p0, p1, q0, q1):
    s = np.linspace(0.0, 1.0, N_SAMPLES)
    a = p0[None] + s[:, None] * (p1 - p0)[None]
    b = q0[None] + s[:, None] * (q1 - q0)[None]
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.min()))


def _brute_point_segment(p, a, b):
    s = np.linspace(0.0, 1.0, 20001)
    pts = a[None] + s[:, None] * (b - a)[None]
    return float(np.sqrt(((pts - p) ** 2).sum(-1).min()))


def _cases(rng):
    """Random pairs plus every degenerate family: zero-length, parallel, collinear, crossing."""
    cases = []
    for _ in range(60):
        cases.append(tuple(rng.normal(size=(4, 3))))
    for _ in range(15):
        p0, p1, q0 = rng.normal(size=(3, 3))
        cases.append((p0, p0.copy(), q0, rng.normal(size=3)))  # first segment a point
        cases.append((p0, p1, q0, q0.copy()))  # second segment a point
        cases.append((p0, p0.copy(), q0, q0.copy()))  # both points
        d = rng.normal(size=3)
        off = rng.normal(size=3)
        cases.append((p0, p0 + d, p0 + off, p0 + off + rng.uniform(-2, 2) * d))  # parallel
        cases.append((p0, p0 + d, p0 + rng.uniform(-1, 2) * d, p0 + rng.uniform(-1, 2) * d))  # collinear
        cases.append((p0, p0 + d, p0 + off, p0 + off + d * (1 + 1e-9)))  # near-parallel
        mid = p0 + 0.5 * (p1 - p0)
        e = rng.normal(size=3)
        cases.append((p0, p1, mid - e, mid + e))  # crossing: distance 0
    return cases


def test_segment_segment_matches_brute_force():
    rng = np.random.default_rng(0)
    fn = jax.jit(geometry.closest_segment_segment)
    for p0, p1, q0, q1 in _cases(rng):
        lam, mu, pc, qc = (np.asarray(x) for x in fn(*(jnp.asarray(v) for v in (p0, p1, q0, q1))))
        assert np.all(np.isfinite([lam, mu])) and np.all(np.isfinite(pc)) and np.all(np.isfinite(qc))
        assert 0.0 <= lam <= 1.0 and 0.0 <= mu <= 1.0
        np.testing.assert_allclose(pc, p0 + lam * (p1 - p0), atol=1e-12, err_msg="point on first segment")
        np.testing.assert_allclose(qc, q0 + mu * (q1 - q0), atol=1e-12, err_msg="point on second segment")
        dist = float(np.linalg.norm(pc - qc))
        brute = _brute_segment_segment(p0, p1, q0, q1)
        # brute force over-estimates by at most half a sample spacing on each segment
        slack = 0.5 * (np.linalg.norm(p1 - p0) + np.linalg.norm(q1 - q0)) / (N_SAMPLES - 1) + 1e-12
        assert brute - slack <= dist <= brute + 1e-9, (p0, p1, q0, q1, dist, brute)


def test_point_segment_matches_brute_force_and_degenerate():
    rng = np.random.default_rng(1)
    fn = jax.jit(geometry.closest_on_segment)
    for _ in range(100):
        p, a, b = rng.normal(size=(3, 3))
        for seg in ((a, b), (a, a.copy())):
            lam, c = (np.asarray(x) for x in fn(*(jnp.asarray(v) for v in (p, *seg))))
            assert np.isfinite(lam) and 0.0 <= lam <= 1.0
            d = float(np.linalg.norm(p - c))
            brute = _brute_point_segment(p, *seg)
            slack = 0.5 * np.linalg.norm(seg[1] - seg[0]) / 20000 + 1e-12
            assert brute - slack <= d <= brute + 1e-9
    # zero-length link: λ = 0, the point itself (errata 10)
    lam, c = fn(jnp.ones(3), jnp.zeros(3), jnp.zeros(3))
    assert float(lam) == 0.0 and np.all(np.asarray(c) == 0.0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_degenerate_cases_finite_in_both_dtypes(dtype):
    z = jnp.zeros(3, dtype)
    e = jnp.array([1.0, 0.0, 0.0], dtype)
    for args in ((z, z, z, z), (z, e, z, e), (z, e, 2 * e, 3 * e), (z, z, e, e), (z, e, e + 1e-7, 2 * e + 1e-7)):
        out = geometry.closest_segment_segment(*args)
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in out)
    # parallel, overlapping, offset by 0.3: distance 0.3, closest points inside the overlap
    off = jnp.array([0.0, 0.3, 0.0], dtype)
    d, pc, qc = geometry.segment_segment_distance(z, 2 * e, e + off, 3 * e + off)
    np.testing.assert_allclose(float(d), 0.3, rtol=1e-6)
    assert 1.0 - 1e-6 <= float(pc[0]) <= 2.0 + 1e-6


def test_wall_distance_is_signed():
    n = jnp.array([1.0, 0.0, 0.0])
    assert float(geometry.wall_distance(n, 0.5, jnp.array([0.2, 0.0, 0.0]))) == pytest.approx(0.3)
    assert float(geometry.wall_distance(n, 0.5, jnp.array([0.7, 0.0, 0.0]))) == pytest.approx(-0.2)


def test_safe_norm_equals_the_norm_nan_and_inf_included_with_a_zero_gradient_at_zero():
    from erg_jax.law.geometry import safe_norm

    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.normal(size=(16, 3)), np.zeros((1, 3)), [[np.nan, 0.0, 1.0], [np.inf, 0.0, 0.0]]])
    np.testing.assert_array_equal(np.asarray(safe_norm(jnp.asarray(xs))), np.linalg.norm(xs, axis=-1))
    g = jax.grad(lambda v: safe_norm(v))(jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(g), np.zeros(3))
    x = jnp.asarray(xs[0])
    np.testing.assert_allclose(np.asarray(jax.grad(safe_norm)(x)), xs[0] / np.linalg.norm(xs[0]), rtol=1e-12)
