"""The prediction as one Pallas kernel (``prediction_form = "kernel"``): a block of arms per
program, one arm per lane.

For a prediction that keeps its state in registers: the whole ``n_pred``-step scan (margins in
the scan) is one ``pallas_call``. Each program takes ``LawStructure.kernel_block`` arms; every
quantity of :mod:`erg_jax.law.predict.elementwise` (the element-wise step and margins) is then a
``(block,)`` vector, the carried state (q̂, q̂̇, the running minimum of the seven margins) stays
in registers across the ``fori_loop``, and the only memory traffic per predicted step is
the per-arm parameters, read again from the (cached) input each step instead of held live
(~300 values live across the loop, which the GPU compiler spills). What the kernel returns is
what the scan returns: the running minimum (7,), q̂ and q̂̇ at t + T; the last sample's margins
and the terminal energy are computed around it (:func:`erg_jax.law.predict.margins.last_sample`,
once per update).

The step is :mod:`erg_jax.law.predict.elementwise`'s code itself, called on the kernel's vectors: the
parameters are unpacked into numpy object arrays of ``(block,)`` vectors, which the
element-wise code indexes as it indexes arrays. So the kernel cannot drift from the JAX law;
``tests/law/predict/test_forms.py`` checks it against the array form (float64, 1e-9) and a loop of
single calls in Pallas' interpret mode, which is how it runs wherever the backend is not
a GPU.

Batching is the caller's ``vmap``: :func:`predict_scan` is written for one arm and
carries a :func:`jax.custom_batching.custom_vmap` rule that folds every vmapped axis
(pairs, the step check's fractions) into the kernel's one batch axis, so the evaluator's
``vmap`` becomes one kernel launch per predicted horizon instead of a grid of one-arm
programs. Forward only: no derivatives through it (``plant.prediction_form = "kernel"``
is for throughput; ``erg-jax tune``'s gradient refinement differentiates the same law in
the element-wise form instead). :func:`lanes` is the kernel machinery itself, which the
plant step's kernel form (:mod:`erg_jax.sim.step.kernel`) shares.
"""

from __future__ import annotations

import functools
import math
import types

import jax
import jax.numpy as jnp
import numpy as np

from erg_jax.law.params import LawStructure, Obstacles, Params
from erg_jax.law.predict.elementwise import sample_slack_list, state_margin_list, step_lists
from erg_jax.law.predict.margins import last_sample

__all__ = ["predict", "predict_scan", "lanes"]


def _inputs(params, structure, q, qd, q_v, obstacles, velocities):
    """What the kernel reads of one arm, as a pytree of arrays."""
    p = {k: getattr(params, k) for k in ("kp", "kd", "dt_pred", "tau_max", "q_min", "q_max", "qd_max", "v_max",
                                         "w_max", "link_radii")}
    p["model"] = params.model
    if structure.sample_margin:
        p["reach"], p["dgrav"] = params.certificate.reach, params.certificate.dgrav
    moving = velocities if structure.obstacle_motion == "velocity" else None
    return {"params": p, "q": q, "qd": qd, "q_v": q_v, "obstacles": obstacles, "velocities": moving}


def _as_params(p):
    """The kernel's parameter dict as the attribute object :mod:`erg_jax.law.predict.elementwise` reads."""
    p = dict(p)
    cert = types.SimpleNamespace(reach=p.pop("reach", None), dgrav=p.pop("dgrav", None))
    return types.SimpleNamespace(certificate=cert, **p)


def _objmap(fn, *trees):
    """``fn`` on every (block,) vector of trees of object arrays (and bare vectors)."""
    def one(*xs):
        if isinstance(xs[0], np.ndarray) and xs[0].dtype == object:
            out = np.empty(xs[0].shape, object)
            for idx in np.ndindex(xs[0].shape):
                out[idx] = fn(*(x[idx] for x in xs))
            return out
        return fn(*xs)

    return jax.tree.map(one, *trees, is_leaf=lambda x: isinstance(x, np.ndarray))


def _columns(x):
    """The columns of a (block, K) array (K a power of two) as K (block,) vectors, by
    halving splits (what Triton lowers: reshape, transpose, split; no loads)."""
    parts = jnp.split(x, x.shape[1], axis=1)
    return [p.reshape(p.shape[:1]) for p in parts]


def _stack_columns(vs):
    """(block, len(vs)) from (block,) vectors (a power of two of them) by pairwise stacks
    (Triton's join), column c = vs[c]."""
    if len(vs) == 1:
        return vs[0].reshape(vs[0].shape + (1,))
    if len(vs) == 2:
        return jnp.stack(vs, axis=-1)
    a, b = _stack_columns(vs[0::2]), _stack_columns(vs[1::2])
    return jnp.stack([a, b], axis=-1).reshape(a.shape[0], 2 * a.shape[1])


def _reader(treedef, shapes, offsets, x_ref):
    """A function that reads one input group of the program's block of arms as a tree of
    (block,) vectors: numpy object arrays of them where a leaf has a shape. Each call is
    one load of the block (block, K), split into its columns in registers: Triton's
    coalescing pass costs each memory operation a walk of the whole kernel, so 300 row
    loads took it minutes where one load per group takes seconds."""

    def tree():
        cols = _columns(x_ref[...])
        leaves = []
        for shape, off in zip(shapes, offsets):
            if shape == ():
                leaves.append(cols[off])
                continue
            arr = np.empty(math.prod(shape), object)
            for k in range(arr.size):
                arr[k] = cols[off + k]
            leaves.append(arr.reshape(shape))
        return jax.tree.unflatten(treedef, leaves)

    return tree


def _prediction_body(structure, read, block, dtype):
    """The prediction scan of a block of arms: (worst (7), q̂ (7), q̂̇ (7)) as 21 vectors."""
    first = {**read[0](), **read[1]()}
    q0, qd0 = [first["q"][i] for i in range(7)], [first["qd"][i] for i in range(7)]
    inf = jnp.full((block,), jnp.inf, dtype)

    def body(j, carry):
        q_h, qd_h, worst = carry
        a = {**read[0](), **read[1]()}  # cached reads every step instead of ~300 live registers
        params, q_v, obstacles = _as_params(a["params"]), a["q_v"], a["obstacles"]
        dt = params.dt_pred
        if a["velocities"] is not None:
            t = j.astype(dtype) * dt
            obstacles = _objmap(lambda x, v: x + t * v, obstacles, a["velocities"])
        tau, qdd, points, twist = step_lists(params, q_h, qd_h, q_v)
        m = state_margin_list(params, structure, q_h, qd_h, tau, points, twist, obstacles, dtype)
        if structure.sample_margin:
            m = [x - s for x, s in zip(m, sample_slack_list(params, qd_h, qdd))]
        worst = [jnp.minimum(w, x) for w, x in zip(worst, m)]
        qd_n = [qd_h[i] + dt * qdd[i] for i in range(7)]
        q_n = [q_h[i] + dt * qd_n[i] for i in range(7)]
        return q_n, qd_n, worst

    q_e, qd_e, worst = jax.lax.fori_loop(0, structure.n_pred, body, (q0, qd0, [inf] * 7))
    return worst + q_e + qd_e


def _pallas():
    from jax.experimental import pallas

    return pallas


def _pack(leaves, n, n_pad, dtype):
    """One input group's leaves (leading axis N) as an (N_pad, K) array (K a power of two),
    with each leaf's trailing shape and first column."""
    shapes = [tuple(x.shape[1:]) for x in leaves]
    sizes = [math.prod(s) for s in shapes]
    offsets = [int(o) for o in np.cumsum([0] + sizes[:-1])]
    rows = _pallas().next_power_of_2(max(sum(sizes), 1))
    packed = jnp.concatenate([x.reshape(n, -1).astype(dtype) for x in leaves], axis=1)  # (N, K)
    packed = jnp.pad(packed, ((0, n_pad - n), (0, rows - packed.shape[1])), mode="edge")
    return packed, shapes, offsets, rows


#: shared memory a program's largest input block may take when Triton re-lays it out for
#: the column splits (the H100/H200 allow 227 KiB a block; 128 KiB leaves room)
_SHARED_BYTES = 128 * 1024


def _block(n: int, widths, itemsize: int, on_gpu: bool, most: int) -> int:
    """Arms per program: ``most``, no more than the batch needs; on a GPU at least one warp
    (32: Triton's smaller blocks crashed the compiler) and at most what keeps the
    widest input block (``widths`` values per arm) within :data:`_SHARED_BYTES` (a float64
    block of 128 arms asked for 256 KiB)."""
    block = min(most, _pallas().next_power_of_2(n))  # a small batch is not padded to a full block
    if on_gpu:
        widest = _pallas().next_power_of_2(max(max(widths), 1))
        cap = 1 << max(int(_SHARED_BYTES // (widest * itemsize)).bit_length() - 1, 0)
        block = max(32, min(block, cap))
    return block


def _call(key, treedefs, groups):
    """The kernel ``key`` = (body, static, number of outputs, name, most arms per program) over
    the two input groups (each a list of leaves with a leading batch axis N): its outputs as
    (N, number of outputs)."""
    body, static, n_out, name, most = key
    n = groups[1][0].shape[0]
    dtype = groups[1][0].dtype
    on_gpu = jax.default_backend() == "gpu"
    block = _block(n, [sum(math.prod(x.shape[1:]) for x in g) for g in groups], jnp.dtype(dtype).itemsize, on_gpu,
                   most)
    n_pad = -(-n // block) * block
    packed = [_pack(g, n, n_pad, dtype) for g in groups]
    out_rows = _pallas().next_power_of_2(n_out)

    def kernel(*refs):
        readers = [_reader(t, shapes, offsets, ref) for t, (_, shapes, offsets, _), ref in zip(treedefs, packed, refs)]
        outs = body(static, readers, block, dtype)
        vs = [jnp.broadcast_to(v, (block,)).astype(dtype) for v in outs]
        vs += [jnp.zeros((block,), dtype)] * (out_rows - len(vs))
        refs[-1][...] = _stack_columns(vs)  # one store (each memory operation costs Triton a walk)

    extra = {}
    if on_gpu:
        from jax.experimental.pallas import triton as pl_triton

        extra["compiler_params"] = pl_triton.CompilerParams(num_warps=max(1, block // 32), num_stages=1)
    out = _pallas().pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((n_pad, out_rows), dtype),
        grid=(n_pad // block,),
        in_specs=[_pallas().BlockSpec((block, rows), lambda i: (i, 0)) for _, _, _, rows in packed],
        out_specs=_pallas().BlockSpec((block, out_rows), lambda i: (i, 0)),
        interpret=not on_gpu,
        name=name,
        **extra,
    )(*(p for p, _, _, _ in packed))
    return out[:n, :n_out]


@functools.lru_cache(maxsize=None)
def _functions(key, treedefs):
    """(one arm) with custom vmap rules that fold every vmapped axis into the kernel's batch."""

    def broadcast(axis_size, groups, batched):
        return tuple([x if b else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, b in zip(g, bg)]
                     for g, bg in zip(groups, batched))

    @jax.custom_batching.custom_vmap
    def many(groups):
        return _call(key, treedefs, groups)

    @many.def_vmap
    def _many_rule(axis_size, in_batched, groups):
        groups = broadcast(axis_size, groups, in_batched[0])
        n = groups[1][0].shape[1]
        out = many(tuple([x.reshape((axis_size * n,) + x.shape[2:]) for x in g] for g in groups))
        return out.reshape((axis_size, n) + out.shape[1:]), True

    @jax.custom_batching.custom_vmap
    def one(groups):
        return many(tuple([x[None] for x in g] for g in groups))[0]

    @one.def_vmap
    def _one_rule(axis_size, in_batched, groups):
        return many(broadcast(axis_size, groups, in_batched[0])), True

    return one


def lanes(body, static, n_out: int, name: str, invariant, varying, dtype, block: int):
    """One arm's element-wise computation as a Pallas kernel over whatever batch the caller
    vmaps it over (one arm per lane, ``block`` arms per program at most: a power of two,
    ``LawStructure.kernel_block``).

    ``body(static, (read_invariant, read_varying), block, dtype)`` runs inside the kernel:
    each ``read`` returns its input tree as (block,) vectors (numpy object arrays of them
    for leaves with a shape; call it again to re-read), and ``body`` returns ``n_out``
    vectors. ``invariant`` and ``varying`` are pytrees of one arm's arrays, packed apart:
    the first (parameters) is meant to be the same through the caller's loops, so that XLA
    can hoist its packing out of them. ``body`` must be a module-level function and
    ``static`` hashable (the vmap rules are cached on them). Returns the (n_out,) outputs.
    """
    leaves, treedefs = [], []
    for tree in (invariant, varying):
        lv, td = jax.tree.flatten(tree)
        leaves.append([jnp.asarray(x, dtype) for x in lv])
        treedefs.append(td)
    return _functions((body, static, n_out, name, block), tuple(treedefs))(tuple(leaves))


def predict_scan(params, structure, q, qd, q_v, obstacles, velocities=None):
    """The prediction scan of one arm (margins in the scan): (running-minimum margins (7,) over
    samples 0..n−1, q̂ (7,) and q̂̇ (7,) at t + T)."""
    inputs = _inputs(params, structure, q, qd, q_v, obstacles, velocities)
    invariant = {"params": inputs.pop("params")}
    out = lanes(_prediction_body, structure, 21, "erg_prediction", invariant, inputs, jnp.result_type(q),
                structure.kernel_block)
    return out[:7], out[7:14], out[14:21]


def predict(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None):
    """:func:`erg_jax.law.predict.predict` in this form: the scan as one kernel
    (:func:`predict_scan`), the last sample around it."""
    worst, q_e, qd_e = predict_scan(params, structure, q, qd, q_v, obstacles, velocities)
    return last_sample(params, structure, q_v, q_e, qd_e, worst, obstacles, velocities)
