"""``jit`` for the tests' own programs that run once on a handful of states: XLA's HLO passes as
always, the CPU backend's LLVM code generation unoptimised (``xla_backend_optimization_level=0``,
as flax does for its slowest tests). The element-wise forms, the Pallas kernels in interpret mode
and their gradients are straight-line graphs of thousands of scalar operations: LLVM's
optimisation of them is most of their compile time, and the optimised code is never run long
enough to pay it back. Measured 2026-12-24 on this 2-core machine: the Exp 5 evaluator's chunk
compiles in 4.9 s instead of 10.6 s at level 0 and runs 4x slower, so this is for programs that
run once, not for rollouts the product times or batches the tests run long. Results are IEEE
arithmetic either way (no fast-math at any level); a test on an unoptimised build still compares
the same HLO against its reference."""

import functools

import jax

#: the XLA options of :func:`jit` (compile options of one program: the rest of the process is
#: compiled as the product is)
QUICK = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@functools.wraps(jax.jit)
def jit(fun, **kwargs):
    """``jax.jit(fun, **kwargs)`` compiled with :data:`QUICK`."""
    return jax.jit(fun, compiler_options=QUICK, **kwargs)
