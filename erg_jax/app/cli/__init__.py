"""``erg-jax``: simulate, sweep, tune, export and drive the ERG of a Franka Panda.

    erg-jax run CONFIG [--out DIR] [--set KEY=VALUE ...] [--force]     one rollout → a run folder
    erg-jax sweep SWEEP.toml [--out DIR] [--set KEY=VALUE ...] [--people N] [--duration S]
                  [--resume | --force] [--process I/N [--coordinator H:P]]   parameter sets × sampled people
    erg-jax report DIR [--html] [--max-robot-moving-rate R] ...        best settings, worst rollouts
    erg-jax viz DIR [--worst K] [--by METRIC] [--spawn]                rerun recordings of the worst
    erg-jax replay DIR --param-set P --scenario S [--out DIR]          one rollout of a results folder, alone
                   [--set KEY=VALUE ...]                             (a falsifier's world under another setting)
    erg-jax falsify CONFIG [--n N] [--method random|cmaes] [--seed S] [--robot nominal|true [--mismatch realistic]]
                    [--ranges FILE] [--population P] [--set KEY=VALUE ...] [--tuned FILE] [--chunk C] [--out DIR]
                    [--resume | --force]                               static worlds that break the guarded limits
    erg-jax falsify CONFIG --people [--event EVENT] [--mismatch realistic|none] ...
                                                                       people and model error searched for a harm
    erg-jax estimate CONFIG --event EVENT [--method ce|mc] [--n N] [--stages K]
                     [--seed S] [--mismatch realistic|none] [--tuned FILE] [--set KEY=VALUE ...] [--out DIR]
                     [--resume | --force]                              how often it harms someone: the rate, its interval
    erg-jax tune PROBLEM.toml [--out DIR] [--set KEY=VALUE ...] [--resume | --force]   search the knobs → tuned.toml
    erg-jax tune [PROBLEM.toml] --revalidate DIR                       measure a tuning result again
    erg-jax export SOURCE [--out tuned.toml] [--set KEY=VALUE ...]     a setting as tuned.toml (SOURCE: a config,
                                                                       a tuned.toml or a tune folder)
    erg-jax guide CONFIG [--people N] [--mismatch realistic|none] [--budget small|full] [--prefer fast|balanced|soft|W]
                  [--sensing-range R] [--set KEY=VALUE ...] [--out DIR] [--resume | --force]
                                                                       the paper's eight guidelines → guide.html, tuned.toml
    erg-jax describe [KEY]                                             every config key: default, unit, bounds, meaning
    erg-jax drive CONFIG [--tuned FILE] [--duration S] [--log DIR] [--plant mujoco|jax]
                  [--erg-mode process|thread|inline|deterministic] [--priority auto|none|N]   the simulated arm in real time
    erg-jax franka --tuned FILE (--robot-ip IP | --dry-run) [--duration S] [--config CONFIG | --target Q]
                   [--erg-mode process|thread|inline] [--priority auto|none|N] [--log DIR]   a Panda through pylibfranka
    erg-jax bench [--workload erg|sweep|controller|certification|layout|peers|prediction|compile] [--out DIR]   benchmarks → results/bench/
    erg-jax study obstacle-motion [--n 32] [--seed 0] [--controller-radii zero|physical]   a seeded comparison
    erg-jax study exp2-mismatch [--quick] [--duration S]               Exp 2 on a mismatched robot
    erg-jax study importance-ceiling --folder F                     what importance sampling could save (from plain runs)
    erg-jax study certification [--n 16] [--seed 5001] [--variants default|horizon|coarse|gains|tilt] [--exp1-window S]
                  [--update-repeats N]                                 what the certified terminal set costs

    erg-jax --no-cache COMMAND ...                                     without the persistent compilation cache

The same key syntax everywhere: ``--set erg.kappa_q=100``, ``--set pd.kp[0]=500`` (one element
of a vector), the keys ``erg-jax describe`` lists. EVENT: robot_moving_contact (every onset),
robot_moving_first_contact (the first onset only, the same on both plants), energy or static
(:data:`erg_jax.batch.adversary.people.EVENTS`).

Inputs are validated before anything is compiled: a bad value exits with status 2 and a
message naming the key, the value and what is allowed, and no results folder is written.
Results are written to a temporary name and renamed into place when complete. Every
command that writes a results folder follows one rule
(:func:`erg_jax.batch.results.store.check_folder`): a folder holding a complete run is
refused unless ``--force``, one holding an interrupted run unless ``--resume`` (continue)
or ``--force`` (start again). Compiled programs are kept in JAX's persistent compilation
cache (:func:`erg_jax.runtime.compilation_cache`: ``~/.cache/erg_jax/jax``, off with
``--no-cache`` or ``ERG_JAX_CACHE=off``), so a resumed or repeated run skips its compiles.

One module per command or pair of commands; :func:`main` only collects their parsers:

  ``options``    the options the commands share (--set, --out, --resume / --force) and their helpers
  ``run``        ``erg-jax run`` and ``erg-jax replay``: one rollout → a run folder
  ``sweep``      ``erg-jax sweep``
  ``report``     ``erg-jax report`` and ``erg-jax viz``: a results folder's report and recordings
  ``adversary``  ``erg-jax falsify`` and ``erg-jax estimate``
  ``tune``       ``erg-jax tune`` and ``erg-jax export``
  ``guide``      ``erg-jax guide``
  ``describe``   ``erg-jax describe``
  ``study``      ``erg-jax study``
  ``bench``      ``erg-jax bench``
  ``franka``     ``erg-jax drive`` and ``erg-jax franka``
"""

from __future__ import annotations

import argparse
import sys

from erg_jax.app.cli import adversary, bench, describe, franka, guide, report, run, study, sweep, tune
from erg_jax.errors import ConfigError, ErgJaxError

__all__ = ["main", "COMMANDS", "parser"]

#: the command modules, in the order ``erg-jax --help`` lists their commands
COMMANDS = (run, sweep, report, adversary, tune, guide, describe, franka, bench, study)


def parser() -> argparse.ArgumentParser:
    """The ``erg-jax`` parser: every command module's subcommands."""
    p = argparse.ArgumentParser(prog="erg-jax", description=__doc__.split("\n\n")[0])
    p.add_argument("--no-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache (default: on, in ~/.cache/erg_jax/jax or "
                        "$XDG_CACHE_HOME/erg_jax/jax; ERG_JAX_CACHE=off turns it off, another value is its folder)")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.add_parser(sub)
    return p


def main(argv=None) -> int:
    from erg_jax import runtime

    runtime.xla_flags()  # before JAX starts
    args = parser().parse_args(argv)
    runtime.compilation_cache(no_cache=args.no_cache)
    try:
        return args.fn(args)
    except ConfigError as e:
        print(f"erg-jax: configuration error: {e}", file=sys.stderr)
        return 2
    except ErgJaxError as e:  # e.g. an existing results folder, a malformed motion file
        print(f"erg-jax: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
