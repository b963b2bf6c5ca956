"""``erg-jax guide``: the paper's eight tuning guidelines as measurements, in order."""

from __future__ import annotations

import math
import pathlib
import sys
import time

import erg_jax.app.cli.options as options
from erg_jax.batch.guide.context import SENSING_RANGE  # numpy only: no JAX before the command starts
from erg_jax.errors import InputError

__all__ = ["add_parser", "cmd_guide", "check_args", "prefer_weight"]


def add_parser(sub) -> None:
    gd = sub.add_parser("guide", help="the paper's eight tuning guidelines as measurements, in order: guide.html "
                                      "and tuned.toml",
                        description="Take the paper's eight tuning guidelines in order, each a measurement that "
                                    "fixes its knobs, validate the result on unseen people and model error, and "
                                    "write guide.html (every step's figure, table, choice and reason) and tuned.toml.")
    gd.add_argument("config", help="scenario config (TOML), e.g. configs/exp6.toml (a [human] section for the "
                                   "obstacle steps)")
    options.add_set(gd)
    gd.add_argument("--people", type=int, default=None, metavar="N",
                    help="training people per measurement (default: the budget's)")
    gd.add_argument("--mismatch", default="realistic",
                    help="model-error preset of the measurements and the validation: realistic "
                         "(erg_jax.sim.mismatch.REALISTIC) or none")
    gd.add_argument("--budget", default="small", help="small (this CPU, ≤ 20 min) or full (a GPU)")
    gd.add_argument("--prefer", default="balanced",
                    help="step 1: fast, balanced (default), soft, or a weight w in [0, 1] of settling time against "
                         "flange stiffness")
    gd.add_argument("--sensing-range", type=float, default=SENSING_RANGE, metavar="R",
                    help=f"step 7: the stated sensing range, m (default {SENSING_RANGE}): a larger ζ is refused")
    options.add_out(gd, "results/guide/<config name>-<budget>")
    options.add_resume(gd, "steps (the step it was in starts again)")
    gd.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None,
                    help="the plant's backend instead of the config's plant.backend")
    gd.set_defaults(fn=cmd_guide)


def prefer_weight(text: str) -> float:
    """``--prefer``: a name of :data:`erg_jax.batch.guide.steps.PREFER` or a weight w in [0, 1]."""
    from erg_jax.batch.guide.steps import PREFER

    if text in PREFER:
        return PREFER[text]
    try:
        w = float(text)
    except ValueError:
        raise InputError("--prefer", text, f"must be one of {sorted(PREFER)} or a weight in [0, 1]") from None
    if not 0.0 <= w <= 1.0:
        raise InputError("--prefer", text, "a weight must be in [0, 1] (1 = fast, 0 = soft)")
    return w


def check_args(args) -> None:
    """Every ``guide`` input checked before anything compiles (InputError: name, value, allowed)."""
    from erg_jax.batch.guide.budget import BUDGETS

    if args.budget not in BUDGETS:
        raise InputError("--budget", args.budget, f"allowed: {', '.join(BUDGETS)}")
    if args.mismatch not in ("realistic", "none"):
        raise InputError("--mismatch", args.mismatch, "allowed: realistic, none")
    if args.people is not None and (isinstance(args.people, bool) or args.people < 2):
        raise InputError("--people", args.people, "must be an integer ≥ 2 (intervals need two people)")
    if not (args.sensing_range > 0 and math.isfinite(args.sensing_range)):
        raise InputError("--sensing-range", args.sensing_range, "must be a positive distance in m")
    if not pathlib.Path(args.config).is_file():
        raise InputError("config", args.config, "must be an existing scenario TOML file")


def cmd_guide(args) -> int:
    from erg_jax.batch.guide import procedure as guide
    from erg_jax.batch.guide.budget import BUDGETS
    from erg_jax.batch.guide.context import Context

    check_args(args)
    w = prefer_weight(args.prefer)
    ctx = Context(args.config, BUDGETS[args.budget], overrides=args.set or [], mismatch=args.mismatch,
                  people=args.people, prefer=w, sensing_range=args.sensing_range, backend=args.backend)
    out = options.out_folder(args.out, "guide", f"{ctx.cfg.name}-{args.budget}")
    t0 = time.perf_counter()
    try:
        state = guide.run(ctx, out, force=args.force, resume=args.resume)
    except KeyboardInterrupt:
        print(f"erg-jax guide: interrupted; the same command with --resume goes on at the step in {out}/state.json",
              file=sys.stderr)
        return 130
    print(f"erg-jax guide: {time.perf_counter() - t0:.0f} s; wrote {out}/guide.html, tuned.toml, state.json")
    for r in state["summary"]:
        print(f"  {r['guideline']} {r['step']}: {r['guide']}   (config: {r['paper']})   validation: {r['effect']}")
    return 0
