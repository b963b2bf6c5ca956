"""erg_jax: tune a trajectory-based Explicit Reference Governor for a Franka Panda by measurement.

The package is laid out in layers, data flowing down the list; a module imports only from its
own layer and those above it in the list (``tests/test_layers.py`` reads the imports and holds
the rules, also the floors inside a layer that each subpackage's docstring names):

  base modules (any layer may use them):
    ``errors``      the root exception ErgJaxError and its kinds
    ``fields``      declarative tables of settings: default, bounds, unit, doc per key; the key syntax
    ``files``       TOML read with a named error; atomic writes of files and folders
    ``memo``        values made once per key and kept: the one cache of experiments and compiled functions
    ``output``      where a command's output goes: its default results folder, its progress messages
    ``provenance``  versions, git commit, device, date of a result
    ``runtime``     process settings a command applies at its entry (XLA's flags, the compilation cache)
  ``law``      the control law for one arm
  ``sim``      the simulated world it is judged in: plant, people, model error, rollout, metrics
  ``config``   config files validated and assembled into an experiment
  ``batch``    many rollouts: the evaluator, results folders, sweeps, the adversary, the tuner, the guide
  ``deploy``   what runs next to a robot (needs the law only)
  ``app``      the ``erg-jax`` command, run folders, reports, recordings, benchmarks

The public API, importable from the top (lazily: importing erg_jax starts no JAX and changes
no process state):

  ``load_config(path, overrides=())`` → Config;   ``build(cfg)`` → Experiment
  ``rollout(params, world, key, shape)`` → Record; ``summarize(record, ...)`` → metrics;
  ``rollout(params, world, key, shape, running=Running(...))`` → the metrics, no record kept
  ``evaluate(ex, params, tracks, keys)`` → metrics [P, S];  ``with_people(ex, keys)``
  ``Controller`` (``Controller.from_file("tuned.toml")``); ``export_tuned(settings, path)``,
  ``load_tuned(path)``; ``ErgJaxError``, ``ConfigError``.
"""

from erg_jax.errors import ConfigError, ErgJaxError

__version__ = "0.1.0"

#: public name → (module, attribute), imported on first use
_PUBLIC = {
    "load_config": ("erg_jax.config", "load"),
    "build": ("erg_jax.config", "build"),
    "with_people": ("erg_jax.config", "with_people"),
    "rollout": ("erg_jax.sim.rollout", "rollout"),
    "summarize": ("erg_jax.sim.metrics", "summarize"),
    "Running": ("erg_jax.sim.metrics", "Running"),
    "evaluate": ("erg_jax.batch.evaluate", "evaluate"),
    "Controller": ("erg_jax.deploy.controller", "Controller"),
    "export_tuned": ("erg_jax.deploy.export", "export"),
    "load_tuned": ("erg_jax.deploy.export", "load"),
}

__all__ = ["ConfigError", "ErgJaxError", *_PUBLIC]


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        module, attr = _PUBLIC[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'erg_jax' has no attribute {name!r}")
