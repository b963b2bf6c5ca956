"""``erg-jax``: run a scenario, benchmark the control law.

    erg-jax run CONFIG [--out DIR] [--set key=value ...] [--force]
    erg-jax bench [--out results/bench] [--quick]
    erg-jax study obstacle-motion [--n 32] [--seed 0]

Configs are validated before anything is compiled; a bad value exits with
status 2 and a message naming the key, the value and what is allowed, and
no results folder is written. Results are written to a temporary folder
that is renamed into place only when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time

from erg_jax.errors import ConfigError, ErgJaxError

__all__ = ["main", "run_experiment"]


def _write_json(path: pathlib.Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def run_experiment(cfg, out: pathlib.Path, *, overrides=(), force: bool = False, quiet: bool = False) -> dict:
    """Simulate ``cfg`` once and write the results folder ``out``. Returns metrics."""
    import jax

    from erg_jax import provenance
    from erg_jax import config as config_lib
    from erg_jax.sim import metrics, rollout as simulate
    from erg_jax.app import runs as report

    out = pathlib.Path(out)
    if out.exists() and not force:
        raise ErgJaxError(f"results folder {str(out)!r} exists: choose another --out or pass --force to replace it")
    ex = config_lib.build(cfg)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    say(f"erg-jax run {cfg.name}: {cfg.scenario['duration']} s, backend {ex.backend}, {cfg.plant['dtype']}, "
        f"device {jax.devices()[0].device_kind}")

    fn = jax.jit(simulate.rollout, static_argnums=3)
    t0 = time.perf_counter()
    compiled = fn.lower(ex.params, ex.world, jax.random.key(0), ex.shape).compile()
    t_compile = time.perf_counter() - t0
    say(f"  compiled in {t_compile:.1f} s")
    t0 = time.perf_counter()
    record = jax.block_until_ready(compiled(ex.params, ex.world, jax.random.key(0)))
    t_run = time.perf_counter() - t0
    say(f"  simulated in {t_run:.2f} s ({cfg.scenario['duration'] / t_run:.1f}x real time)")
    m = metrics.to_json(metrics.summarize(
        record, ex.ref_start, cfg.metrics["target_tolerance"], ex.t_erg, ex.body_mass, ex.energy_limit,
        cfg.metrics["moving_threshold"],
    ))
    if cfg.pose_reference is not None:
        if cfg.pose_reference["kind"] == "plate":  # a moving target has no "steps": see tracking_error_integral
            m["time_to_target"] = None
        m["ik_failures"] = ex.ik_failures

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        report.write_timeseries(record, tmp)
        report.plot_rollout(record, tmp / "plot.png", title=f"{cfg.name}: {cfg.description}")
        _write_json(tmp / "metrics.json", m)
        manifest = {
            "command": "erg-jax run",
            "config_file": cfg.source,
            "overrides": list(overrides),
            "config": cfg.as_dict(),
            "backend": ex.backend,
            "dtype": cfg.plant["dtype"],
            "versions": provenance.versions(),
            "git": provenance.git_commit(),
            "device": provenance.device_info(),
            "date": provenance.now_utc(),
            "wall_time_s": {"compile": t_compile, "run": t_run},
            "units": metrics.METRIC_UNITS,
            "files": ["metrics.json", "timeseries.npz", "timeseries.csv", "plot.png"],
        }
        _write_json(tmp / "manifest.json", manifest)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    say(f"  wrote {out}/ (metrics.json, manifest.json, timeseries.npz/.csv, plot.png)")
    return m


def _print_metrics(m: dict) -> None:
    width = max(len(k) for k in m)
    for k, v in m.items():
        print(f"  {k:<{width}}  {v}")


def _cmd_run(args) -> int:
    from erg_jax import config as config_lib

    cfg = config_lib.load(args.config, args.set or [])
    out = pathlib.Path(args.out) if args.out else pathlib.Path("results") / "runs" / (
        f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    m = run_experiment(cfg, out, overrides=args.set or [], force=args.force)
    _print_metrics(m)
    return 0


def _cmd_bench(args) -> int:
    from erg_jax.app import bench

    if args.workload == "controller":
        bench.controller_main(out_dir=pathlib.Path(args.out), repeats=200 if args.quick else 2000)
        return 0
    if args.workload == "sweep":
        bench.sweep_main(out_dir=pathlib.Path(args.out), batches=args.batch,
                         backends=tuple(args.backends.split(",")), duration=args.duration)
        return 0
    bench.main(
        out_dir=pathlib.Path(args.out),
        quick=args.quick,
        batches=args.batch,
        rollout_backends=tuple(args.backends.split(",")),
        mjx_duration=args.mjx_duration,
    )
    return 0


def _cmd_study(args) -> int:
    from erg_jax import provenance
    from erg_jax.app import studies

    table = studies.obstacle_motion(n=args.n, seed=args.seed)
    table.update(date=provenance.now_utc(), versions=provenance.versions(), device=provenance.device_info(),
                 git=provenance.git_commit())
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"obstacle-motion-n{args.n}-seed{args.seed}.json"
    _write_json(path, table)
    print("| DSM obstacle model | rollouts with contact | robot moving into the person | energy over ISO/TS 15066 limit "
          "| max energy ratio | mean min distance | mean contact time |")
    print("|---|---|---|---|---|---|---|")
    for name, r in table["variants"].items():
        cell = lambda key, rate: f"{r[key]}/{r['rollouts']} [{r[rate][0]:.2f}, {r[rate][1]:.2f}]"  # noqa: E731
        print(f"| {name} | {cell('contact_rollouts', 'contact_rate_wilson95')} "
              f"| {cell('robot_moving_contact_rollouts', 'robot_moving_contact_rate_wilson95')} "
              f"| {cell('energy_over_limit_rollouts', 'energy_over_limit_rate_wilson95')} "
              f"| {r['energy_ratio_max']:.3g} | {r['min_distance_mean_m'] * 100:.1f} cm | {r['contact_time_mean_s']:.2f} s |")
    print(f"wrote {path}")
    return 0


def _cmd_sweep(args) -> int:
    from erg_jax.batch import sweep

    sw = sweep.load(args.sweep)
    out = pathlib.Path(args.out) if args.out else pathlib.Path("results") / "sweeps" / sw.name
    try:
        summary = sweep.run(sw, out, resume=args.resume, force=args.force, backend=args.backend)
    except KeyboardInterrupt:
        return 130
    best = [r for r in summary if r["rates"]["static_violation"]["count"] == 0]
    key = "time_to_target_mean"
    scored = [r for r in best if r["means"].get(key, {}).get("mean") is not None]
    kinds = {}
    for r in summary:
        for k, n in r["violations_by_kind"].items():
            kinds[k] = kinds.get(k, 0) + (n > 0)
    print(f"{len(best)} of {len(summary)} parameter sets without any static violation"
          + ("" if not any(kinds.values()) else " (sets with a violation, by kind: "
             + ", ".join(f"{k.removeprefix('violation_')} {n}" for k, n in kinds.items() if n) + ")"))
    if scored:
        r = min(scored, key=lambda r: r["means"][key]["mean"])
        print(f"fastest of them (mean {key} {r['means'][key]['mean']:.3f} s): " +
              ", ".join(f"{k}={v:.4g}" for k, v in r["parameters"].items()))
    return 0


def _cmd_report(args) -> int:
    from erg_jax.batch import sweep

    text = sweep.report(args.dir, max_robot_moving_rate=args.max_robot_moving_rate,
                        max_energy_rate=args.max_energy_rate, all_kinds=args.all_kinds, top=args.top)
    print(text)
    print(f"wrote {pathlib.Path(args.dir) / 'report.md'}")
    if args.html:
        from erg_jax.app import page

        print(f"wrote {page.write(args.dir, max_robot_moving_rate=args.max_robot_moving_rate, max_energy_rate=args.max_energy_rate, all_kinds=args.all_kinds, top=args.top)}")
    return 0


def _cmd_viz(args) -> int:
    from erg_jax.app import viz

    entries = viz.viz(args.dir, args.by, args.worst, out=args.out, spawn=args.spawn)
    bad = [e for e in entries if not e["match"]]
    print(f"wrote {len(entries)} recording(s) to {pathlib.Path(args.out) if args.out else pathlib.Path(args.dir) / 'viz'}/"
          + (f"; {len(bad)} did not reproduce the stored metrics (said in each recording)" if bad else ""))
    return 0


def _cmd_rerun(args) -> int:
    from erg_jax.app import runs as report
    from erg_jax.batch import sweep

    ex, sc, key, rec, m = sweep.rerun(args.dir, args.param_set, args.scenario)
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.dir) / "reruns" / f"p{args.param_set}-s{args.scenario}"
    if out.exists() and not args.force:
        raise ErgJaxError(f"results folder {str(out)!r} exists: choose another --out or pass --force to replace it")
    out.mkdir(parents=True, exist_ok=True)
    report.write_timeseries(rec, out)
    report.plot_rollout(rec, out / "plot.png", title=f"{args.dir}: parameter set {args.param_set}, scenario {args.scenario}")
    _write_json(out / "metrics.json", m)
    _print_metrics(m)
    print(f"wrote {out}/")
    return 0


def _cmd_tune(args) -> int:
    from erg_jax.batch import tune

    pb = tune.load(args.problem)
    out = pathlib.Path(args.out) if args.out else pathlib.Path("results") / "tune" / pb.name
    res = tune.run(pb, out, force=args.force, backend=args.backend)
    val = res.get("validation")
    if val:
        for label in ("base", "tuned"):
            v = val[label]
            what = f"{pb.maximize} (maximised)" if pb.maximize else f"mean {pb.objective}"
            value = -v["objective_mean"] if pb.maximize else v["objective_mean"]
            print(f"{label:>5} on the validation motions: {what} {value:.4f}; "
                  f"static violations {v['static_violation']['count']}, robot-moving contacts "
                  f"{v['robot_moving_contact']['count']}, energy over limit {v['energy_over_limit']['count']}; "
                  + ", ".join(f"{k}={x:.4g}" for k, x in v["parameters"].items()))
        if pb.maximize:
            b, t = val["base"], val["tuned"]
            print(f"largest feasible {pb.maximize} found: {-t['objective_mean']:.4g} (base {-b['objective_mean']:.4g}, "
                  f"{'feasible' if b['feasible'] else 'infeasible'} here)")
        elif val["improvement"] is not None:
            print(f"improvement of the objective over the base setting: {100 * val['improvement']:.1f} %")
        print(f"wrote {out / 'tuned.toml'}")
    return 0


def _cmd_export(args) -> int:
    from erg_jax import provenance
    from erg_jax import config as config_lib
    from erg_jax.deploy import export

    cfg = config_lib.load(args.config, args.set or [])
    path = export.export(cfg, args.out, {"source": str(args.config), "overrides": list(args.set or []),
                                         "git": provenance.git_commit(), "date": provenance.now_utc()})
    print(f"wrote {path}")
    return 0


def _cmd_drive(args) -> int:
    from erg_jax import config as config_lib
    from erg_jax.deploy import realtime
    from erg_jax.deploy.controller import Controller

    cfg = config_lib.load(args.config, args.set or [])
    ctl = Controller.from_file(args.tuned) if args.tuned else Controller(cfg)
    ex = config_lib.build(cfg, backend="jax")
    print(f"erg-jax drive: {cfg.name} at 1 kHz wall-clock time for {args.duration:g} s, controller from "
          f"{args.tuned or args.config}")
    realtime.drive(ctl, ex, args.duration, pathlib.Path(args.log) if args.log else None)
    if args.log:
        print(f"wrote {args.log}/timing.json, loop.npz")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="erg-jax", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="simulate one scenario and write a results folder")
    p.add_argument("config", help="scenario TOML file, e.g. configs/exp1.toml")
    p.add_argument("--out", help="results folder (default: results/runs/<name>-<time>)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. erg.kappa_q=100")
    p.add_argument("--force", action="store_true", help="replace an existing results folder")
    p.set_defaults(fn=_cmd_run)
    b = sub.add_parser("bench", help="measure the ERG update and batched rollouts; write results/bench/")
    b.add_argument("--out", default="results/bench")
    b.add_argument("--quick", action="store_true", help="fewer repetitions and batch sizes")
    b.add_argument("--batch", type=lambda s: [int(x) for x in s.split(",")], default=None,
                   help="comma-separated batch sizes for the batched figures")
    b.add_argument("--backends", default="jax",
                   help="plant backends for the batched rollouts, comma-separated: jax,mjx (mjx needs a GPU "
                        "to compile in reasonable time)")
    b.add_argument("--mjx-duration", type=float, default=1.0, help="rollout length (s) for the mjx backend")
    b.add_argument("--workload", choices=["erg", "sweep", "controller"], default="erg",
                   help="erg: the control law (ERG update, Exp 1 rollouts); sweep: the evaluator on the Exp 6-like "
                        "sweep workload against a loop of single rollouts; controller: the single-instance "
                        "controller's update and torque latency")
    b.add_argument("--duration", type=float, default=10.0, help="rollout length (s) for --workload sweep")
    b.set_defaults(fn=_cmd_bench)
    st = sub.add_parser("study", help="compare the static and velocity obstacle models of the DSM on seeded intrusions")
    st.add_argument("which", choices=["obstacle-motion"])
    st.add_argument("--n", type=int, default=32, help="number of seeded intrusions")
    st.add_argument("--seed", type=int, default=0)
    st.add_argument("--out", default="results/studies")
    st.set_defaults(fn=_cmd_study)
    sw = sub.add_parser("sweep", help="evaluate parameter sets x sampled people from a sweep file")
    sw.add_argument("sweep", help="sweep TOML file, e.g. sweeps/exp1-kappa.toml")
    sw.add_argument("--out", help="results folder (default: results/sweeps/<name>)")
    sw.add_argument("--resume", action="store_true", help="complete an interrupted sweep, keeping its finished chunks")
    sw.add_argument("--force", action="store_true", help="replace an existing results folder")
    sw.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None, help="override plant.backend")
    sw.set_defaults(fn=_cmd_sweep)
    rp = sub.add_parser("report", help="summarize a sweep results folder (best settings, worst rollouts) as Markdown")
    rp.add_argument("dir")
    rp.add_argument("--max-robot-moving-rate", type=float, default=0.0)
    rp.add_argument("--max-energy-rate", type=float, default=0.0)
    rp.add_argument("--all-kinds", action="store_true", help="count every limit, also those the DSM does not guard")
    rp.add_argument("--top", type=int, default=5)
    rp.add_argument("--html", action="store_true",
                    help="also write DIR/report.html: one self-contained page (plots, tables, links to recordings)")
    rp.set_defaults(fn=_cmd_report)
    vz = sub.add_parser("viz", help="rerun recordings (.rrd) of the worst rollouts of a sweep by one metric")
    vz.add_argument("dir", help="sweep results folder")
    vz.add_argument("--worst", type=int, default=3, help="how many rollouts (default 3)")
    vz.add_argument("--by", default="min_distance",
                    help="metric of metrics.parquet to rank by (lowest first for min_*, else highest; default min_distance)")
    vz.add_argument("--out", help="folder for the .rrd files (default DIR/viz)")
    vz.add_argument("--spawn", action="store_true", help="open the recordings in the rerun viewer where one is available")
    vz.set_defaults(fn=_cmd_viz)
    rr = sub.add_parser("rerun", help="re-simulate one rollout of a sweep alone and write a run folder")
    rr.add_argument("dir")
    rr.add_argument("--param-set", type=int, required=True)
    rr.add_argument("--scenario", type=int, required=True)
    rr.add_argument("--out")
    rr.add_argument("--force", action="store_true")
    rr.set_defaults(fn=_cmd_rerun)
    tu = sub.add_parser("tune", help="search the controller's knobs for a tuning problem and export the result")
    tu.add_argument("problem", help="tuning problem TOML, e.g. sweeps/exp6-tune.toml")
    tu.add_argument("--out", help="results folder (default: results/tune/<name>)")
    tu.add_argument("--force", action="store_true")
    tu.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None)
    tu.set_defaults(fn=_cmd_tune)
    dr = sub.add_parser("drive", help="run the simulated arm in real time through the single-instance controller")
    dr.add_argument("config", help="scenario TOML (plant, references, obstacles; and the controller unless --tuned)")
    dr.add_argument("--tuned", help="an exported tuned.toml to control with")
    dr.add_argument("--duration", type=float, default=3.0, help="seconds of wall-clock time")
    dr.add_argument("--log", help="folder for timing.json and loop.npz")
    dr.add_argument("--set", action="append", metavar="KEY=VALUE")
    dr.set_defaults(fn=_cmd_drive)
    ex_ = sub.add_parser("export", help="write a config's controller as a tuned.toml for Controller.from_file")
    ex_.add_argument("config")
    ex_.add_argument("--out", required=True)
    ex_.add_argument("--set", action="append", metavar="KEY=VALUE")
    ex_.set_defaults(fn=_cmd_export)
    args = parser.parse_args(argv)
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
