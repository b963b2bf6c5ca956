"""Strict test configuration: float64 available, no silent rank promotion."""

import erg_jax  # noqa: F401  (first: sets XLA's CPU flags before JAX starts)
import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
