"""``erg-jax falsify`` (a search for worlds, or people, that break a setting) and ``erg-jax estimate``
(how often a setting harms someone: the rate and its interval)."""

from __future__ import annotations

import erg_jax.app.cli.options as options
from erg_jax.batch.adversary.people import EVENTS  # the harms (a light module: numpy only)

__all__ = ["add_parser", "cmd_falsify", "cmd_estimate"]

_EVENT_HELP = ("robot_moving_contact (every contact onset with the robot moving into the person), "
               "robot_moving_first_contact (the first onset only, the same on both plants), energy (over the "
               "ISO/TS 15066 limit) or static (a limit the DSM guards)")


def add_parser(sub) -> None:
    fz = sub.add_parser("falsify", help="search static worlds (or people) for a violation of what the config's DSM "
                                        "guards; a results folder like a sweep's",
                        description="Search static worlds (start, joint steps, walls, spheres, capsules), or with "
                                    "--people the person's motion and the model error, for a violation of the "
                                    "limits the config's DSM guards (or a harm). Writes a results folder like a "
                                    "sweep's: erg-jax report, viz and replay read it.")
    fz.add_argument("config", help="scenario config (TOML), e.g. configs/exp3.toml (its controller and plant are judged)")
    options.add_set(fz)
    fz.add_argument("--tuned", metavar="FILE", help="control with this tuned.toml's setting (before any --set)")
    fz.add_argument("--n", type=int, default=256, help="rollouts (worlds or people) in all (default 256)")
    fz.add_argument("--method", choices=["random", "cmaes", "ce"], default="random",
                    help="random: world i from (seed, i); cmaes: an adversary minimising the guarded plant margin "
                         "(with --people: the harm's score); ce: the cross-entropy method, with --people only")
    fz.add_argument("--seed", type=int, default=0, help="seed of the drawn worlds or of the search (default 0)")
    fz.add_argument("--ranges", metavar="FILE", help="TOML file narrowing the ranges worlds are drawn in "
                                                    "(erg_jax.batch.adversary.worlds.RANGES; e.g. "
                                                    "configs/falsify/ranges.toml)")
    fz.add_argument("--chunk", type=int, help="rollouts per compiled call (default: 16 on a CPU, as many as fit on "
                                              "an accelerator; cmaes: one population)")
    fz.add_argument("--population", type=int, help="cmaes: worlds per generation (default Hansen's 4 + 3 ln d; "
                                                   "a wide one suits an accelerator)")
    fz.add_argument("--robot", choices=["nominal", "true"], default=None,
                    help="nominal (the default for static worlds): the plant is the robot the controller models (its "
                         "link radii, no latency), what a guarantee is about; true (always with --people): the "
                         "config's [plant.robot] (physical capsules, friction)")
    fz.add_argument("--people", action="store_true",
                    help="search people and model error (the person's 13 coordinates and the [mismatch] draws) "
                         "instead of static worlds, on the config's own scene, for --event")
    fz.add_argument("--event", choices=list(EVENTS), default="robot_moving_first_contact",
                    help=f"with --people: the harm searched for (its score is minimised): {_EVENT_HELP}; default "
                         "robot_moving_first_contact, the safety case's count")
    fz.add_argument("--mismatch", choices=["realistic", "none"], default=None,
                    help="the model error drawn with each person or world (the REALISTIC preset, or none; default: "
                         "realistic with --people, none for static worlds, where it needs --robot true)")
    fz.add_argument("--mismatch-seed", type=int, default=0, help="the seed of the model-error draws (default 0)")
    options.add_out(fz, "results/falsify/<name>-<method>-seed<S>-n<N>")
    options.add_resume(fz)
    fz.set_defaults(fn=cmd_falsify)

    es = sub.add_parser("estimate", help="how often a setting harms a person drawn with realistic model error: "
                                         "the rate and its interval",
                        description="Estimate the probability that a setting harms a person drawn with model error "
                                    "(adaptive importance sampling by the cross-entropy method, or plain Monte "
                                    "Carlo), with its interval; a results folder of every rollout.")
    es.add_argument("config", help="scenario config (TOML), e.g. configs/exp6.toml (its scene and controller; its "
                                   "scripted person replaced by sampled people)")
    options.add_set(es)
    es.add_argument("--tuned", metavar="FILE", help="control with this tuned.toml's setting (before any --set)")
    es.add_argument("--event", default="robot_moving_first_contact", choices=list(EVENTS),
                    help=f"the harm whose probability is estimated: {_EVENT_HELP}; default "
                         "robot_moving_first_contact, the safety case's count (a plain run reports every harm "
                         "beside it)")
    es.add_argument("--method", choices=["ce", "mc"], default="ce",
                    help="ce: adaptive importance sampling by the cross-entropy method (unbiased, with its effective "
                         "sample size); mc: plain Monte Carlo (exact Clopper-Pearson interval)")
    es.add_argument("--n", type=int, default=256, help="rollouts per stage (ce) or in all (mc); default 256")
    es.add_argument("--stages", type=int, default=4, help="ce: adaptation stages at most before the final one "
                                                         "(default 4)")
    es.add_argument("--seed", type=int, default=0, help="seed of the drawn points (default 0)")
    es.add_argument("--mismatch", choices=["realistic", "none"], default="realistic",
                    help="the model error drawn with each person (default: the REALISTIC preset)")
    es.add_argument("--mismatch-seed", type=int, default=0, help="the seed of the model-error draws (default 0)")
    es.add_argument("--chunk", type=int, help="rollouts per compiled call (default 16 on a CPU)")
    options.add_out(es, "results/estimate/<name>-<event>-<method>-seed<S>-n<N>")
    options.add_resume(es, "stages")
    es.set_defaults(fn=cmd_estimate)


def _overrides(args) -> list[str]:
    from erg_jax.batch import knobs

    return (knobs.tuned_overrides(args.tuned) if args.tuned else []) + list(args.set or [])


def cmd_falsify(args) -> int:
    from erg_jax.batch.adversary import falsify
    from erg_jax.errors import InputError

    overrides = _overrides(args)
    try:
        if args.people:
            if args.ranges or args.robot == "nominal":
                raise InputError("--ranges" if args.ranges else "--robot", args.ranges or args.robot,
                                 "not with --people: people are judged on the config's true robot, in its own scene")
            f = falsify.run_people(args.config, overrides, n=args.n, method=args.method, seed=args.seed,
                                   event=args.event, mismatch=args.mismatch or "realistic",
                                   mismatch_seed=args.mismatch_seed, chunk=args.chunk, out=args.out,
                                   resume=args.resume, force=args.force, population=args.population)
        else:
            f = falsify.run(args.config, overrides, n=args.n, method=args.method, seed=args.seed, ranges=args.ranges,
                            chunk=args.chunk, out=args.out, resume=args.resume, force=args.force,
                            robot=args.robot or "nominal", population=args.population,
                            mismatch=args.mismatch or "none", mismatch_seed=args.mismatch_seed)
    except KeyboardInterrupt:
        return 130
    print("\n".join(falsify.summary_lines(f)))
    return 0


def cmd_estimate(args) -> int:
    from erg_jax.batch.adversary import estimate

    try:
        r = estimate.run(args.config, _overrides(args), event=args.event, method=args.method, n=args.n,
                         stages=args.stages, seed=args.seed, mismatch=args.mismatch, mismatch_seed=args.mismatch_seed,
                         chunk=args.chunk, out=args.out, resume=args.resume, force=args.force)
    except KeyboardInterrupt:
        return 130
    print("\n".join(estimate.summary_lines(r)))
    return 0
