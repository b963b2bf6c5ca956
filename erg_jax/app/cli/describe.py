"""``erg-jax describe [KEY]``: every config key with its default, unit, allowed values and meaning."""

from __future__ import annotations

__all__ = ["add_parser", "cmd_describe"]


def add_parser(sub) -> None:
    d = sub.add_parser("describe", help="every config key (or one, or a section) with its default, unit, allowed "
                                        "values and meaning",
                       description="List the keys of a scenario config, one a line: `section.key = default [unit] "
                                   "(allowed values): meaning`, from the one table the configs are validated "
                                   "against. These are the keys --set takes (an index sets one element of a "
                                   "vector: pd.kp[0]=500).")
    d.add_argument("key", nargs="?", metavar="KEY",
                   help="a key (erg.kappa_q, pd.kp[0]) or a section (erg, plant.robot); default: every key")
    d.set_defaults(fn=cmd_describe)


def cmd_describe(args) -> int:
    from erg_jax.config import schema

    print(schema.describe(args.key))
    return 0
