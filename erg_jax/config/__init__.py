"""The config layer: TOML files validated against one declarative schema, and the
assembly of a validated config into an :class:`Experiment` (traced pytrees,
static shape, people, plant)."""

from erg_jax.config.assemble import *  # noqa: F401,F403
from erg_jax.config.assemble import __all__  # noqa: F401
