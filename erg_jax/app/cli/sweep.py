"""``erg-jax sweep``: parameter sets × sampled people from a sweep file, into a results folder."""

from __future__ import annotations

import erg_jax.app.cli.options as options

__all__ = ["add_parser", "cmd_sweep"]


def add_parser(sub) -> None:
    sw = sub.add_parser("sweep", help="evaluate parameter sets x sampled people from a sweep file",
                        description="Evaluate a sweep file's parameter sets against its sampled people (and model "
                                    "error), chunk by chunk, into a results folder: manifest.json, metrics.parquet "
                                    "(one row per rollout), summary.json (rates with exact intervals, means with "
                                    "t intervals) and plots; `erg-jax report DIR` reads it. The sweep file's format: "
                                    "sweeps/README.md.")
    sw.add_argument("sweep", help="sweep file (TOML), e.g. sweeps/exp1-kappa.toml")
    options.add_out(sw, "results/sweeps/<name>")
    options.add_set(sw, "the sweep's base config, after the sweep file's own overrides")
    sw.add_argument("--people", type=int, metavar="N",
                    help="sample N people instead of the sweep file's [human] count (its seed and weights kept)")
    sw.add_argument("--duration", type=float, metavar="S",
                    help="each rollout S seconds long: a shortcut for --set scenario.duration=S")
    options.add_resume(sw)
    sw.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None,
                    help="the plant's backend instead of the base config's plant.backend")
    sw.add_argument("--process", metavar="I/N", default=None,
                    help="one of N processes writing into the same --out (e.g. one per GPU, with "
                         "CUDA_VISIBLE_DEVICES=I): this one computes the chunks c with c mod N = I; the last to "
                         "finish writes the results")
    sw.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                    help="with --process: join the N processes into one JAX job first (jax.distributed.initialize; "
                         "process 0 serves HOST:PORT)")
    sw.set_defaults(fn=cmd_sweep)


def overrides(args) -> list[str]:
    """The base config's overrides of the command line: ``--duration``, then ``--set``."""
    options.check_seconds("--duration", args.duration)
    return ([f"scenario.duration={args.duration!r}"] if args.duration is not None else []) + list(args.set or [])


def cmd_sweep(args) -> int:
    from erg_jax.batch import sweep

    options.check_count("--people", args.people)
    sw = sweep.load(args.sweep, overrides(args), people=args.people)
    out = options.out_folder(args.out, "sweep", sw.name)
    process = None if args.process is None else sweep.parse_process(args.process)
    try:
        summary = sweep.run(sw, out, resume=args.resume, force=args.force, backend=args.backend, process=process,
                            coordinator=args.coordinator)
    except KeyboardInterrupt:
        return 130
    if summary is None:  # a process of several; another one writes the results
        return 0
    from erg_jax.batch.results import report

    best = [r for r in summary if r["rates"]["static_violation"]["count"] == 0]
    key = "time_to_target_mean"
    scored = sorted((r for r in best if r["means"].get(key, {}).get("mean") is not None),
                    key=lambda r: report.rank_key(r, key))
    kinds = {}
    for r in summary:
        for k, n in r["violations_by_kind"].items():
            kinds[k] = kinds.get(k, 0) + (n > 0)
    print(f"{len(best)} of {len(summary)} parameter sets without any static violation"
          + ("" if not any(kinds.values()) else " (sets with a violation, by kind: "
             + ", ".join(f"{k.removeprefix('violation_')} {n}" for k, n in kinds.items() if n) + ")"))
    if scored:  # a set with a rollout that never settled cannot be the fastest (report.RANK_RULE)
        r = scored[0]
        never = r["rates"].get("never_settled", {}).get("count", 0)
        print(f"fastest of them (mean {key} {r['means'][key]['mean']:.3f} s over {r['means'][key]['n']} rollouts"
              + (f"; {never} of {r['rollouts']} never settled: no set settles every time" if never else "") + "): "
              + ", ".join(f"{k}={v:.4g}" for k, v in r["parameters"].items()))
    return 0
