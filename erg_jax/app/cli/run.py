"""``erg-jax run`` (one rollout of a config → a run folder) and ``erg-jax replay`` (one rollout of a
results folder, alone → a run folder inside it)."""

from __future__ import annotations

import pathlib
import time

import erg_jax.app.cli.options as options

__all__ = ["add_parser", "cmd_run", "cmd_replay"]


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="simulate one scenario once and write a run folder",
                       description="Simulate one scenario config once (one rollout) and write a run folder: "
                                   "metrics.json, manifest.json, timeseries.npz/.csv and plot.png.")
    p.add_argument("config", help="scenario config (TOML), e.g. configs/exp1.toml")
    options.add_out(p, "results/runs/<name>-<date>-<time>")
    options.add_set(p)
    options.add_force(p)
    p.set_defaults(fn=cmd_run)

    rp = sub.add_parser("replay", help="re-simulate one rollout of a results folder alone (DIR/replays/pP-sS)",
                        description="Re-simulate one rollout of a sweep's, falsifier's or estimate's results folder "
                                    "alone, with its setting, person, model error and seed, and write a run folder "
                                    "(the same metrics as stored: tested).")
    rp.add_argument("dir", help="a results folder of erg-jax sweep, falsify or estimate")
    rp.add_argument("--param-set", type=int, required=True,
                    help="the rollout's parameter set P (metrics.parquet's param_set; 0 for falsify and estimate)")
    rp.add_argument("--scenario", type=int, required=True, help="the rollout's scenario S (metrics.parquet's scenario)")
    options.add_set(rp, "the run's config (a falsifier's static worlds only: the same world and model error, "
                        "judged as the run judged it, under another setting)")
    options.add_out(rp, "DIR/replays/pP-sS")
    options.add_force(rp)
    rp.set_defaults(fn=cmd_replay)


def cmd_run(args) -> int:
    from erg_jax import config as config_lib
    from erg_jax.app import runs

    cfg = config_lib.load(args.config, args.set or [])
    out = options.out_folder(args.out, "run", f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    m = runs.run_experiment(cfg, out, overrides=args.set or [], force=args.force)
    options.print_metrics(m)
    return 0


def cmd_replay(args) -> int:
    from erg_jax import config as config_lib, files
    from erg_jax.app import runs
    from erg_jax.batch import replay
    from erg_jax.batch.results import store

    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.dir) / "replays" / f"p{args.param_set}-s{args.scenario}"
    store.check_folder(out, store.COMPLETE if out.exists() else None, force=args.force)  # before simulating
    ex, sc, key, rec, m = replay.replay(args.dir, args.param_set, args.scenario, overrides=args.set or ())
    if args.set:
        m = {**m, "replayed_with": list(args.set)}  # not the run's own setting
    m = {**m, "geometry": config_lib.geometry(ex.config)}  # which robot judged
    with files.replace_folder(out) as tmp:
        runs.write_timeseries(rec, tmp)
        runs.plot_rollout(rec, tmp / "plot.png",
                          title=f"{args.dir}: parameter set {args.param_set}, scenario {args.scenario}"
                          + (f"\nreplayed with --set {', '.join(x.split('=', 1)[0] for x in args.set)} (values: "
                             "metrics.json, replayed_with)" if args.set else ""))
        options.write_json(tmp / "metrics.json", m)
    options.print_metrics(m)
    print(f"wrote {out}/")
    return 0
