"""Config files: TOML checked against one declarative schema, and assembled into an
experiment. Imports the base modules, the law and the simulation.

  ``schema``    the config file's sections as tables; Config, load, validate
  ``assemble``  a Config made into an Experiment (people, references, plant)

    cfg = config.load("configs/exp1.toml", ["erg.kappa_q=100"])   # validated, or ConfigError
    ex = config.build(cfg)                                         # params, world, shape, regions
"""

from erg_jax.config.assemble import (
    CACHED, Experiment, build, experiment, geometry, human_body, people_at, people_params, resolve_backend, sample_people,
    static_obstacles, with_people,
)
from erg_jax.config.schema import Config, apply_overrides, describe, load, loads, raw, units, validate

__all__ = ["CACHED", "Config", "Experiment", "apply_overrides", "build", "describe", "experiment", "geometry", "human_body", "load", "loads", "people_at", "people_params", "raw",
           "resolve_backend", "sample_people", "static_obstacles", "units", "validate", "with_people"]
