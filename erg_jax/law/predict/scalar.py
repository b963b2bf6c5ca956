"""The element-wise forms' algebra: every quantity a scalar, and min / max whose derivatives
cannot be lost under jit.

3-vectors are tuples of three scalars, 3×3 matrices tuples of rows; under the evaluator's
``vmap`` each scalar is a (batch,) array, so what is built from these is a graph of
element-wise operations (the prediction's step, :mod:`erg_jax.law.predict.elementwise`, and the
plant's, :mod:`erg_jax.sim.step.elementwise`, share them). :func:`minimum`, :func:`maximum`,
:func:`min_of` and :func:`max_of` are used by the array form as well: their derivatives are
chosen by a comparison, which rounding under jit cannot turn into 0 or NaN.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["minimum", "maximum", "min_of", "max_of", "clip", "min_list", "max_list", "add", "sub", "scale", "dot",
           "cross", "matvec", "matmul", "sym_matvec", "vec", "mat", "safe_div", "safe_norm", "clip01"]


def minimum(a, b):
    """min(a, b), element-wise, with its derivative chosen by a comparison.

    ``jnp.minimum``'s derivative tests each operand for equality with the result; under
    ``jit`` XLA may recompute an operand of a large element-wise graph with other rounding
    (fused multiply-adds contracted in one copy and not in the other), so that neither
    equals the result and the derivative is 0 (found on a CPU: the gradient of a clipped
    torque through the element-wise plant step was wrong by 30 % under jit, right without).
    A select on a <= b cannot lose it. Values are jnp.minimum's, NaN propagated."""
    return jnp.where((a <= b) | (a != a), a, b)


def maximum(a, b):
    """max(a, b) as :func:`minimum` (a derivative that cannot be lost under jit)."""
    return jnp.where((a >= b) | (a != a), a, b)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def min_of(x, axis: int = -1):
    """``jnp.min(x, axis)`` (the same program without derivatives) whose derivative is the
    tangent of the (first) smallest element, chosen by argmin.

    ``jnp.min``'s derivative divides by the number of elements equal to the result. Under
    ``jit`` an element may be recomputed with other rounding (as in :func:`minimum`), so that
    none equals the result and the derivative is 0/0 = NaN (found on a CPU: the tuner's
    refinement gradient through the DSM's torque margin, compiled without LLVM's optimisation).
    Ties: the first element takes it all (jnp.min shares it). ``x`` must not be empty."""
    return jnp.min(x, axis=axis)


def _tangent_at(choose, x, t, axis):
    """The tangent ``t`` at the element of ``x`` that ``choose`` (argmin, argmax) picks."""
    return jnp.squeeze(jnp.take_along_axis(t, choose(x, axis=axis, keepdims=True), axis=axis), axis)


@min_of.defjvp
def _min_of_jvp(axis, primals, tangents):
    (x,), (t,) = primals, tangents
    return jnp.min(x, axis=axis), _tangent_at(jnp.argmin, x, t, axis)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def max_of(x, axis: int = -1):
    """``jnp.max(x, axis)`` as :func:`min_of` (a derivative that cannot be 0/0)."""
    return jnp.max(x, axis=axis)


@max_of.defjvp
def _max_of_jvp(axis, primals, tangents):
    (x,), (t,) = primals, tangents
    return jnp.max(x, axis=axis), _tangent_at(jnp.argmax, x, t, axis)


def clip(x, lo, hi):
    """jnp.clip(x, lo, hi) from :func:`minimum` and :func:`maximum`."""
    return minimum(maximum(x, lo), hi)


def min_list(values):
    """The smallest of a list of scalars, by :func:`minimum` from the first."""
    out = values[0]
    for v in values[1:]:
        out = minimum(out, v)
    return out


def max_list(values):
    """The largest of a list of scalars, by :func:`maximum` from the first."""
    out = values[0]
    for v in values[1:]:
        out = maximum(out, v)
    return out


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def matvec(r, v):
    return tuple(r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2] for i in range(3))


def matmul(a, b):
    return tuple(tuple(a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)) for i in range(3))


def sym_matvec(s, v):
    """(xx, yy, zz, xy, xz, yz) times v."""
    xx, yy, zz, xy, xz, yz = s
    return (xx * v[0] + xy * v[1] + xz * v[2], xy * v[0] + yy * v[1] + yz * v[2], xz * v[0] + yz * v[1] + zz * v[2])


def vec(a):
    """A 3-tuple of an indexable (an array (3,), a numpy object array of a kernel's vectors)."""
    return tuple(a[k] for k in range(3))


def mat(a):
    """A tuple of three rows of a (3, 3) indexable."""
    return tuple(tuple(a[r, c] for c in range(3)) for r in range(3))


def safe_div(num, den, tiny):
    """num / den where den > tiny, else 0 (no NaN in either derivative)."""
    ok = den > tiny
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def safe_norm(v):
    """‖v‖ of a 3-tuple with a zero gradient at 0 (``geometry.safe_norm``)."""
    n2 = dot(v, v)
    pos = n2 > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


def clip01(x):
    return clip(x, 0.0, 1.0)
