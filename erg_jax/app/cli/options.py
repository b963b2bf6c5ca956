"""The options the commands share, written once: ``--set``, ``--out``, ``--resume`` / ``--force``,
and the small helpers every command's body uses (its results folder, printing metrics)."""

from __future__ import annotations

import pathlib

from erg_jax import files
from erg_jax.output import results_folder

__all__ = ["SET_HELP", "add_set", "add_out", "add_resume", "add_force", "out_folder", "write_json", "print_metrics",
           "check_count", "check_seconds"]

#: what ``--set`` does, the same on every command
SET_HELP = ("override a value of {what} (repeatable): KEY as in a config file, dotted, with an index for one "
            "element of a vector (erg.kappa_q=100, pd.kp[0]=500); VALUE in TOML "
            "syntax (a bare word is a string). `erg-jax describe KEY` says what a key means and allows")


def add_set(parser, what: str = "the config") -> None:
    """``--set KEY=VALUE`` (repeatable): applied after the file's own values; ``what`` names
    what it overrides in the help."""
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP.format(what=what))


def add_out(parser, default: str) -> None:
    """``--out DIR``: the results folder; ``default``: the folder when it is not given, in words."""
    parser.add_argument("--out", metavar="DIR", help=f"results folder (default: {default})")


def add_resume(parser, unit: str = "chunks") -> None:
    """``--resume`` and ``--force``, one of them (the rule of every results folder:
    :func:`erg_jax.batch.results.store.check_folder`)."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true",
                       help=f"continue an interrupted run in --out, keeping its finished {unit}; refused if any input "
                            f"changed (the refusal names the key, its stored and its new value)")
    group.add_argument("--force", action="store_true",
                       help="start again: replace what --out holds (a complete or an interrupted run)")


def add_force(parser) -> None:
    """``--force`` for a command whose folder is written whole (nothing to resume)."""
    parser.add_argument("--force", action="store_true", help="replace an existing results folder")


def out_folder(given, command: str, name: str) -> pathlib.Path:
    """``--out`` as given, else the command's default (:func:`erg_jax.output.results_folder`)."""
    return pathlib.Path(given) if given else results_folder(command, name)


def write_json(path, obj) -> None:
    files.write_json(path, obj, allow_nan=False)


def print_metrics(m: dict) -> None:
    width = max(len(k) for k in m)
    for k, v in m.items():
        print(f"  {k:<{width}}  {v}")


def check_count(name: str, value, low: int = 1) -> None:
    """An option's integer ``value`` must be >= ``low`` (InputError naming the option)."""
    from erg_jax.errors import InputError

    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
        raise InputError(name, value, f"must be an integer >= {low}")


def check_seconds(name: str, value) -> None:
    """An option's ``value`` must be a finite number of seconds > 0 (InputError naming the option)."""
    import math

    from erg_jax.errors import InputError

    if value is not None and not (value > 0 and math.isfinite(value)):
        raise InputError(name, value, "must be a number of seconds > 0")
