"""``erg-jax``: simulate, sweep, tune, export and drive the ERG of a Franka Panda.

    erg-jax run CONFIG [--out DIR] [--set key=value ...] [--force]      one rollout → a run folder
    erg-jax sweep SWEEP.toml [--out DIR] [--resume] [--force] [--process I/N [--coordinator H:P]]   parameter sets × sampled people
    erg-jax report DIR [--html] [--max-robot-moving-rate R] ...        best settings, worst rollouts
    erg-jax replay DIR --param-set P --scenario S [--out DIR]          one rollout of a sweep, alone
                   [--set key=value ...]                             (a falsifier's world under another setting)
    erg-jax viz DIR [--worst K] [--by METRIC] [--spawn]                rerun recordings of the worst
    erg-jax falsify CONFIG [--n N] [--method random|cmaes] [--seed S] [--robot nominal|true [--mismatch realistic]]
                    [--ranges FILE] [--population P] [--set key=value ...] [--tuned FILE] [--chunk C] [--out DIR]
                    [--resume] [--force]                               static worlds that break the guarded limits
    erg-jax falsify CONFIG --people [--event EVENT] [--mismatch realistic|none] ...
                                                                       people and model error searched for a harm
    erg-jax estimate CONFIG --event EVENT [--method ce|mc] [--n N] [--stages K]
                     [--seed S] [--mismatch realistic|none] [--tuned FILE] [--set key=value ...] [--out DIR]
                                                                       how often it harms someone: the rate, its interval
    erg-jax tune PROBLEM.toml [--out DIR] [--force | --resume]         search the knobs, export tuned.toml
    erg-jax tune [PROBLEM.toml] --revalidate DIR                       measure a tuning result again
    erg-jax export CONFIG --out tuned.toml [--set key=value ...]       a config's controller as tuned.toml
    erg-jax guide CONFIG [--people N] [--mismatch realistic|none] [--budget small|full] [--prefer fast|balanced|soft|W]
                  [--sensing-range R] [--out DIR] [--force]        the paper's eight guidelines, measured → guide.html, tuned.toml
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

Modules: ``franka`` holds ``erg-jax drive`` and ``erg-jax franka``.

(``rerun`` is an alias of ``replay``.) EVENT: robot_moving_contact (every onset),
robot_moving_first_contact (the first onset only, the same on both plants), energy or
static (:data:`erg_jax.batch.adversary.people.EVENTS`). Configs are validated before anything
is compiled; a bad value exits with status 2 and a message naming the key,
the value and what is allowed, and no results folder is written. Results
are written to a temporary folder that is renamed into place only when
complete.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from erg_jax import files
from erg_jax.errors import ConfigError, ErgJaxError, InputError
from erg_jax.batch.adversary.people import EVENTS as _EVENTS  # the harms (a light module: numpy only)

__all__ = ["main"]


def _write_json(path: pathlib.Path, obj) -> None:
    files.write_json(path, obj, allow_nan=False)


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
    from erg_jax.app import runs

    m = runs.run_experiment(cfg, out, overrides=args.set or [], force=args.force)
    _print_metrics(m)
    return 0


def _cmd_bench(args) -> int:
    from erg_jax.app.bench import harness as bench, compile as bench_compile, controller as bench_controller, erg as bench_erg, layout as bench_layout, prediction as bench_prediction, sweep as bench_sweep, peers

    backends = bench.plant_backends(args.backends)  # a named error before anything compiles
    if args.batch is not None and any(b < 1 for b in args.batch):
        raise InputError("--batch", ",".join(map(str, args.batch)), "must be positive batch sizes, comma-separated")
    if args.workload == "compile":
        bench_compile.main(out_dir=pathlib.Path(args.out), rounds=2 if args.quick else 3, duration=args.duration or 0.3)
        return 0
    if args.workload == "certification":
        bench_controller.certification_main(out_dir=pathlib.Path(args.out), repeats=200 if args.quick else 1000)
        return 0
    if args.workload == "layout":
        bench_layout.main(out_dir=pathlib.Path(args.out), batches=args.batch, repeats=200 if args.quick else 1000,
                          duration=args.duration or 1.0, names=args.layouts.split(",") if args.layouts else None)
        return 0
    if args.workload == "prediction":
        bench_prediction.main(out_dir=pathlib.Path(args.out), batches=args.batch, repeats=3 if args.quick else 5)
        return 0
    if args.workload == "peers":
        peers.main(out_dir=pathlib.Path(args.out), batches=args.batch, repeats=5 if args.quick else 20)
        return 0
    if args.workload == "controller":
        bench_controller.main(out_dir=pathlib.Path(args.out), repeats=200 if args.quick else 2000)
        return 0
    if args.workload == "sweep":
        bench_sweep.main(out_dir=pathlib.Path(args.out), batches=args.batch, backends=backends,
                         duration=args.duration or 10.0, forms=tuple(args.forms.split(",")))
        return 0
    bench_erg.main(
        out_dir=pathlib.Path(args.out),
        quick=args.quick,
        batches=args.batch,
        rollout_backends=backends,
        mjx_duration=args.mjx_duration,
    )
    return 0


def _print_exp2_mismatch(table: dict) -> None:
    print("Exp 2 on the true robot: min wall distance (negative = crossed) over the 1 kHz plant steps; "
          "points = joint points and flange (the paper's c·p ≤ d), physical = the Panda's capsules.")
    print("| variant | mismatch | points: min wall distance | when (s) | nearest | physical: min wall distance "
          "| physical: crossed (s) | max joint speed / limit | violations (points) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, v in table["variants"].items():
        p, ph = v["points"], v["physical"]
        mis = ", ".join(f"{k} {x:g}" for k, x in v["mismatch"].items()) if name not in ("paper", "all nominal") \
            else ("none" if name == "paper" else "every factor at its nominal value")
        viol = ", ".join(f"{k.removeprefix('violation_')} {x:.3g}" for k, x in p.items()
                         if k.startswith("violation_") and x) or "none"
        crossed = "no" if ph["crossed_from_s"] is None else f"{ph['crossed_from_s']:.2f}–{ph['crossed_until_s']:.2f}"
        print(f"| {name} | {mis} | {p['min_wall_distance_m'] * 100:.2f} cm | {p['closest_period_start_s']:.2f} "
              f"| {p['closest_point']} | {ph['min_wall_distance_m'] * 100:.2f} cm | {crossed} "
              f"| {p['max_joint_speed_ratio']:.3f} | {viol} |")
    search = table.get("corner_search")
    if search:
        from erg_jax.batch.stats import format_rate

        for geo in ("points", "physical"):
            s = search[geo]
            lo, hi = s["min_wall_distance_m"]
            print(f"{search['corners']} corners of the ranges, {geo}: min wall distance {lo * 100:.2f} to "
                  f"{hi * 100:.2f} cm; crossed in {format_rate(s['crossing'])}")


def _print_certification(table: dict) -> None:
    from erg_jax.batch.stats import format_rate

    fmt = lambda xs: ", ".join("—" if x is None else f"{x:.2f}" for x in xs)  # noqa: E731
    timed = all("update" in r for r in table["variants"].values())
    print("| variant | Exp 1 time to target (s) | Exp 1 violations | Exp 3 reference gap (rad) | Exp 3 min wall "
          "distance | Exp 6 tracking error (rad·s) | Exp 6 contact |" + (" update median / p99 (ms) |" if timed else ""))
    print("|---|---|---|---|---|---|---|" + ("---|" if timed else ""))
    gone = lambda r: ("; non-finite: " + ", ".join(  # noqa: E731
        e for e in ("exp1", "exp3") if r[e].get("nonfinite")) if any(r[e].get("nonfinite") for e in ("exp1", "exp3"))
        else "")
    for name, r in table["variants"].items():
        te = r["exp6"]["tracking_error_integral"]
        print(f"| {name} | {fmt(r['exp1']['time_to_target_s'])} | {r['exp1']['violations'] or 'none'}{gone(r)} | "
              f"{fmt(r['exp3']['reference_gap_rad'])} | {r['exp3']['min_wall_distance_m'] * 100:.1f} cm | "
              f"{te['mean']:.3f} [{te['ci95'][0]:.3f}, {te['ci95'][1]:.3f}] | {format_rate(r['exp6']['contact'])}"
              + (f", non-finite {format_rate(r['exp6']['nonfinite'])}" if r["exp6"].get("nonfinite", {}).get("count") else "")
              + " |"
              + (f" {r['update']['update_median_ms']:.2f} / {r['update']['update_p99_ms']:.2f} |" if timed else ""))


def _certification_done(path: pathlib.Path, args) -> dict:
    """The variants an interrupted ``study certification`` already measured (``--resume``), or {}.
    An unfinished file without ``--resume``, or one of other people, seed or window, is refused."""
    if not path.is_file():
        if args.resume:
            raise InputError("--resume", True, f"nothing to resume: {path} does not exist")
        return {}
    old = json.loads(path.read_text())
    if not args.resume:
        if old.get("complete") is False:
            raise InputError("--resume", False, f"{path} holds an interrupted study ({len(old['variants'])} variant(s) "
                                                f"done): --resume continues it; delete the file to start again")
        return {}
    same = {"people": {"count": args.n, "seed": args.seed}, "exp1_window_s": args.exp1_window or 3.0}
    for k, v in same.items():
        if old.get(k) != v:
            raise InputError("--resume", True, f"{path} was measured with {k} = {old.get(k)!r}, not {v!r}")
    return old["variants"]


def _cmd_study(args) -> int:
    from erg_jax import provenance
    from erg_jax.app import studies

    if args.which == "certification":
        args.n = 16 if args.n is None else args.n
        args.seed = 5001 if args.seed is None else args.seed
        if args.update_repeats < 0:
            raise InputError("--update-repeats", args.update_repeats, "must be a number of calls >= 0")
        if args.exp1_window is not None and not args.exp1_window > 0:
            raise InputError("--exp1-window", args.exp1_window, "must be a positive number of seconds")
        variants = studies.VARIANT_SETS[args.variants]
        variants = variants() if callable(variants) else variants
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        suffix = "" if args.variants == "default" else f"-{args.variants}"
        suffix += "" if args.exp1_window is None else f"-window{args.exp1_window:g}"
        path = out / f"certification{suffix}-n{args.n}-seed{args.seed}.json"
        done = _certification_done(path, args)

        def save(table, complete=False):  # after every variant: an interrupted study loses one at most
            _write_json(path, {**table, "complete": complete, **provenance.stamp()})

        table = studies.certification(people=args.n, seed=args.seed, variants=variants, exp1_window=args.exp1_window,
                                      done=done, on_variant=save)
        if args.update_repeats:  # the update's time beside each variant, in the same run
            from erg_jax.app.bench import controller as bench_controller

            for name, over in variants.items():
                if "update" in table["variants"][name]:
                    continue  # kept from the interrupted run
                row = bench_controller.controller_latency(args.update_repeats, "float64", False, tuple(over))
                table["variants"][name]["update"] = {k: row[k] for k in ("update_median_ms", "update_p99_ms")}
                save(table)
            table["update_timing"] = {"repeats": args.update_repeats, "what": "Controller.update, Exp 6 constraint "
                                      "set, float64, this machine (erg-jax bench --workload certification)"}
        table.update(provenance.stamp())
        save(table, complete=True)
        _print_certification(table)
        print(f"wrote {path}")
        return 0
    if args.which == "importance-ceiling":
        from erg_jax.batch.adversary import estimate

        if not args.folder:
            raise InputError("--folder", args.folder, "must name a finished erg-jax estimate --method mc folder")
        table = {**estimate.ceiling_of(args.folder), **provenance.stamp()}
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"importance-ceiling-{pathlib.Path(args.folder).resolve().name}.json"
        _write_json(path, table)
        if table["ratio_cross_validated"] is None:
            print(f"importance-ceiling {args.folder}: {table['why']}")
        else:
            print(f"importance-ceiling {args.folder}: {table['harms']} harms in {table['n']} plain rollouts "
                  f"(p = {table['p']:.4f}); the cross-entropy proposal fitted to them saves "
                  f"{table['ratio_cross_validated']:.2f}x per rollout on held-out points "
                  f"({table['ratio_in_sample']:.2f}x in-sample, optimistic)")
            for r, v in table["by_rounds"].items():
                print(f"  {r} adaptation round(s): {v['ratio_cross_validated']:.2f}x cross-validated, "
                      f"{v['ratio_in_sample']:.2f}x in-sample; coordinates adapted per fold {v['adapted_coordinates_per_fold']}")
        print(f"wrote {path}")
        return 0
    if args.which == "exp2-mismatch":
        table = studies.exp2_mismatch(duration=args.duration, ends=not args.quick, corners=not args.quick)
        table.update(provenance.stamp())
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "exp2-mismatch.json"
        _write_json(path, table)
        _print_exp2_mismatch(table)
        print(f"wrote {path}")
        return 0
    args.n = 32 if args.n is None else args.n
    args.seed = 0 if args.seed is None else args.seed
    table = studies.obstacle_motion(n=args.n, seed=args.seed, controller_radii=args.controller_radii,
                                    **({} if args.duration is None else {"duration": args.duration}))
    table.update(provenance.stamp())
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"obstacle-motion-n{args.n}-seed{args.seed}-controller-{args.controller_radii}.json"
    _write_json(path, table)
    from erg_jax.batch.stats import RATE_METHOD, format_rate

    print(f"Rates: k/n [{RATE_METHOD} interval]; 0 of n also gives the one-sided 95 % upper bound after ≤.")
    print("| DSM obstacle model | rollouts with contact | robot moving into the person | energy over ISO/TS 15066 limit "
          "| max energy ratio | mean min distance | mean contact time |")
    print("|---|---|---|---|---|---|---|")
    for name, r in table["variants"].items():
        print(f"| {name} | {format_rate(r['contact'])} | {format_rate(r['robot_moving_contact'])} "
              f"| {format_rate(r['energy_over_limit'])} "
              f"| {r['energy_ratio_max']:.3g} | {r['min_distance_mean_m'] * 100:.1f} cm | {r['contact_time_mean_s']:.2f} s |")
    print(f"wrote {path}")
    return 0


def _cmd_sweep(args) -> int:
    from erg_jax.batch import sweep

    sw = sweep.load(args.sweep)
    out = pathlib.Path(args.out) if args.out else pathlib.Path("results") / "sweeps" / sw.name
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


def _cmd_report(args) -> int:
    from erg_jax.batch.results import report

    text = report.markdown(args.dir, max_robot_moving_rate=args.max_robot_moving_rate,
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


def _cmd_replay(args) -> int:
    from erg_jax.app import runs as report
    from erg_jax.batch import replay

    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.dir) / "replays" / f"p{args.param_set}-s{args.scenario}"
    if out.exists() and not args.force:  # before simulating
        raise ErgJaxError(f"results folder {str(out)!r} exists: choose another --out or pass --force to replace it")
    from erg_jax import config as config_lib

    ex, sc, key, rec, m = replay.replay(args.dir, args.param_set, args.scenario, overrides=args.set or ())
    if args.set:
        m = {**m, "replayed_with": list(args.set)}  # not the run's own setting
    m = {**m, "geometry": config_lib.geometry(ex.config)}  # which robot judged
    with files.replace_folder(out) as tmp:
        report.write_timeseries(rec, tmp)
        report.plot_rollout(rec, tmp / "plot.png",
                            title=f"{args.dir}: parameter set {args.param_set}, scenario {args.scenario}"
                            + (f"\nreplayed with --set {', '.join(x.split('=', 1)[0] for x in args.set)} (values: "
                               "metrics.json, replayed_with)" if args.set else ""))
        _write_json(tmp / "metrics.json", m)
    _print_metrics(m)
    print(f"wrote {out}/")
    return 0


def _cmd_falsify(args) -> int:
    from erg_jax.batch.adversary import falsify

    from erg_jax.batch import knobs

    overrides = (knobs.tuned_overrides(args.tuned) if args.tuned else []) + (args.set or [])
    try:
        if args.people:
            if args.ranges or args.robot == "nominal":
                raise InputError("--ranges" if args.ranges else "--robot", args.ranges or args.robot,
                                 "not with --people: people are judged on the config's true robot, in its own scene")
            f = falsify.run_people(args.config, overrides, n=args.n, method=args.method, seed=args.seed,
                                   event=args.event, mismatch=args.mismatch or "realistic", mismatch_seed=args.mismatch_seed,
                                   chunk=args.chunk, out=args.out, resume=args.resume, force=args.force,
                                   population=args.population)
        else:
            f = falsify.run(args.config, overrides, n=args.n, method=args.method, seed=args.seed, ranges=args.ranges,
                            chunk=args.chunk, out=args.out, resume=args.resume, force=args.force,
                            robot=args.robot or "nominal", population=args.population,
                            mismatch=args.mismatch or "none", mismatch_seed=args.mismatch_seed)
    except KeyboardInterrupt:
        return 130
    print("\n".join(falsify.summary_lines(f)))
    return 0


def _cmd_estimate(args) -> int:
    from erg_jax.batch import knobs
    from erg_jax.batch.adversary import estimate

    overrides = (knobs.tuned_overrides(args.tuned) if args.tuned else []) + (args.set or [])
    try:
        r = estimate.run(args.config, overrides, event=args.event, method=args.method, n=args.n, stages=args.stages,
                         seed=args.seed, mismatch=args.mismatch, mismatch_seed=args.mismatch_seed, chunk=args.chunk,
                         out=args.out, resume=args.resume, force=args.force)
    except KeyboardInterrupt:
        return 130
    print("\n".join(estimate.summary_lines(r)))
    return 0


def _first_contact(v: dict) -> str:
    """' (k at the first contact)' of a validation row that has the plant-independent count (older
    best.json files have none)."""
    first = v.get("robot_moving_first_contact")
    return f" ({first['count']} at the first contact)" if first else ""


def _cmd_tune(args) -> int:
    from erg_jax.batch.search import tune

    if args.revalidate:
        pb = tune.load(args.problem) if args.problem else None
        res = tune.revalidate(args.revalidate, pb, backend=args.backend)
        val = res["validation"]
        pb = pb or tune.loads(json.loads((pathlib.Path(args.revalidate) / "manifest.json").read_text())["problem"],
                              res["problem_file"])
        out = pathlib.Path(args.revalidate)
    else:
        if not args.problem:
            raise ErgJaxError("tune: give a tuning problem (PROBLEM.toml), or --revalidate DIR")
        pb = tune.load(args.problem)
        out = pathlib.Path(args.out) if args.out else pathlib.Path("results") / "tune" / pb.name
        res = tune.run(pb, out, force=args.force, resume=args.resume, backend=args.backend)
    refused = res.get("exported", "tuned.toml") is None
    if refused:  # said first: no setting is handed over
        print(f"{res.get('refused', 'erg-jax tune: nothing exported')} (every candidate is in "
              f"{out / 'candidates.parquet'}, the validation in {out / 'best.json'})")
    val = res.get("validation")
    if val:
        where = "training motions (validation = 'train')" if pb.validation == tune.TRAIN else "validation motions"
        if val.get("plant"):
            where += f" ({val['plant']} plant)"
        for label in ("base", "tuned"):
            v = val[label]
            what = f"{pb.maximize} (maximised)" if pb.maximize else f"mean {pb.objective}"
            value = -v["objective_mean"] if pb.maximize else v["objective_mean"]
            print(f"{label:>5} on the {where}: {what} {value:.4f}; "
                  f"static violations {v['static_violation']['count']}, robot-moving contacts "
                  f"{v['robot_moving_contact']['count']}{_first_contact(v)}, energy over limit "
                  f"{v['energy_over_limit']['count']}; "
                  + ", ".join(f"{k}={x:.4g}" for k, x in v["parameters"].items()))
        if pb.maximize:
            b, t = val["base"], val["tuned"]
            print(f"largest feasible {pb.maximize} found: {-t['objective_mean']:.4g} (base {-b['objective_mean']:.4g}, "
                  f"{'feasible' if b['feasible'] else 'infeasible'} here)")
        elif val["improvement"] is not None:
            print(f"improvement of the objective over the base setting: {100 * val['improvement']:.1f} %")
    if refused:
        return 1
    print(f"wrote {out / 'tuned.toml'}")
    return 0


def _cmd_export(args) -> int:
    from erg_jax import provenance
    from erg_jax import config as config_lib
    from erg_jax.deploy import export

    cfg = config_lib.load(args.config, args.set or [])
    path = export.export(cfg.controller, args.out, {"source": str(args.config), "overrides": list(args.set or []),
                                                    "git": provenance.git_commit(), "date": provenance.now_utc()})
    print(f"wrote {path}")
    return 0


def _guide_prefer(text: str) -> float:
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


def _check_guide_args(args) -> None:
    """Every ``guide`` input checked before anything compiles (InputError: name, value, allowed)."""
    import math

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


def _cmd_guide(args) -> int:
    from erg_jax.batch.guide import procedure as guide
    from erg_jax.batch.guide.budget import BUDGETS
    from erg_jax.batch.guide.context import Context

    _check_guide_args(args)
    w = _guide_prefer(args.prefer)
    ctx = Context(args.config, BUDGETS[args.budget], overrides=args.set or [], mismatch=args.mismatch,
                  people=args.people, prefer=w, sensing_range=args.sensing_range, backend=args.backend)
    out = pathlib.Path(args.out) if args.out else pathlib.Path("results") / "guide" / f"{ctx.cfg.name}-{args.budget}"
    t0 = time.perf_counter()
    try:
        state = guide.run(ctx, out, force=args.force)
    except KeyboardInterrupt:
        print(f"erg-jax guide: interrupted; run the same command again to resume at the step in {out}/state.json",
              file=sys.stderr)
        return 130
    print(f"erg-jax guide: {time.perf_counter() - t0:.0f} s; wrote {out}/guide.html, tuned.toml, state.json")
    for r in state["summary"]:
        print(f"  {r['guideline']} {r['step']}: {r['guide']}   (config: {r['paper']})   validation: {r['effect']}")
    return 0


def main(argv=None) -> int:
    from erg_jax import runtime

    runtime.xla_flags()  # before JAX starts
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
    b.add_argument("--workload", choices=["erg", "sweep", "controller", "certification", "layout", "peers", "prediction", "compile"], default="erg",
                   help="erg: the control law (ERG update, Exp 1 rollouts); sweep: the evaluator on the Exp 6-like "
                        "sweep workload against a loop of single rollouts; controller: the single-instance "
                        "controller's update and torque latency; certification: the update of the paper's "
                        "setting beside the certified ones (step check, sample margin), interleaved; layout: the "
                        "compiled layouts of the prediction side by side (equality, update latency, throughput); peers: the "
                        "internal model's dynamics (M, C qd, g, solve) beside mjx.forward and frax (if installed); prediction: "
                        "the DSM's prediction alone in each prediction form (equality, predicted steps/s); compile: "
                        "a first call's trace, lowering, compile and run, at XLA's default level and level 0, the "
                        "law's helpers jitted and inlined, a fresh process per row")
    b.add_argument("--layouts", default=None,
                   help="layout: comma-separated names among lu, cholesky, elementwise, kernel, physics, "
                        "kernel/elementwise, kernel/kernel (default: all; on a CPU all but the Pallas kernels' three, which "
                        "run in interpret mode there)")
    b.add_argument("--forms", default="array",
                   help="sweep: comma-separated plant.prediction_form values measured one after the other "
                        "(array, elementwise, kernel; default array), each optionally with '/' and a "
                        "plant.physics_form (array, elementwise, kernel), e.g. kernel/kernel")
    b.add_argument("--duration", type=float, default=None,
                   help="rollout length (s) for --workload sweep (default 10), layout (default 1) and compile (default 0.3)")
    b.set_defaults(fn=_cmd_bench)
    st = sub.add_parser("study", help="obstacle-motion: the static and velocity obstacle models of the DSM on seeded "
                                      "intrusions; exp2-mismatch: Exp 2's wall on a realistically mismatched robot")
    st.add_argument("which", choices=["obstacle-motion", "exp2-mismatch", "certification", "importance-ceiling"])
    st.add_argument("--quick", action="store_true",
                    help="exp2-mismatch: the nominal values only (no range ends, no corners of the ranges)")
    st.add_argument("--duration", type=float, default=None,
                    help="exp2-mismatch: shorten the rollouts (s, past the last reference; default: the config's); "
                         "obstacle-motion: the rollout length (s, default 5)")
    st.add_argument("--n", type=int, default=None,
                    help="number of seeded intrusions (obstacle-motion, default 32) or Exp 6 people (certification, "
                         "default 16)")
    st.add_argument("--controller-radii", choices=["zero", "physical"], default="zero",
                    help="obstacle-motion: the link radii the controller assumes (the physical capsules judge)")
    st.add_argument("--seed", type=int, default=None, help="obstacle-motion: default 0; certification: the Exp 6 people's seed, default 5001")
    st.add_argument("--variants", choices=["default", "horizon", "coarse", "gains", "tilt"], default="default",
                    help="certification: the variants measured (default: paper, certified, + step check, + sample "
                         "margin; horizon: certified and + step check at horizons 0.2/0.4/0.6 s, studies.HORIZONS; coarse: its 6 ms rows; gains: the paper's law and certified + step check at 0.2/0.6 s "
                         "with the paper's K_D and with the K_D that raises the torque level to 0.2 and 0.3 J; tilt: certified + "
                         "step check with V's set at 0.2 s and the tilted set erg.tilt at 0.2 and 0.6 s, "
                         "studies.tilt_variants)")
    st.add_argument("--exp1-window", type=float, default=None,
                    help="certification: hold each Exp 1 reference this many seconds (default: the paper's 3 s)")
    st.add_argument("--update-repeats", type=int, default=0,
                    help="certification: also time each variant's controller update over this many calls (0: not)")
    st.add_argument("--folder", help="importance-ceiling: a finished erg-jax estimate --method mc folder")
    st.add_argument("--resume", action="store_true",
                    help="certification: continue an interrupted study from its file (saved after every variant)")
    st.add_argument("--out", default="results/studies")
    st.set_defaults(fn=_cmd_study)
    sw = sub.add_parser("sweep", help="evaluate parameter sets x sampled people from a sweep file")
    sw.add_argument("sweep", help="sweep TOML file, e.g. sweeps/exp1-kappa.toml")
    sw.add_argument("--out", help="results folder (default: results/sweeps/<name>)")
    sw.add_argument("--resume", action="store_true", help="complete an interrupted sweep, keeping its finished chunks")
    sw.add_argument("--force", action="store_true", help="replace an existing results folder")
    sw.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None, help="override plant.backend")
    sw.add_argument("--process", metavar="I/N", default=None,
                    help="one of N processes writing into the same --out (e.g. one per GPU, with "
                         "CUDA_VISIBLE_DEVICES=I): this one computes the chunks c with c mod N = I; the last to "
                         "finish writes the results")
    sw.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                    help="with --process: join the N processes into one JAX job first (jax.distributed.initialize; "
                         "process 0 serves HOST:PORT)")
    sw.set_defaults(fn=_cmd_sweep)
    rp = sub.add_parser("report", help="summarize a sweep (or falsify) results folder (best settings, worst "
                                       "rollouts) as Markdown")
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
    rr = sub.add_parser("replay", aliases=["rerun"],
                        help="re-simulate one rollout of a sweep alone and write a run folder (DIR/replays/pP-sS)")
    rr.add_argument("dir")
    rr.add_argument("--param-set", type=int, required=True)
    rr.add_argument("--scenario", type=int, required=True)
    rr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="a falsifier's static world under another setting (repeatable), e.g. a margin: the same "
                         "world and model error, judged as the run judged it")
    rr.add_argument("--out")
    rr.add_argument("--force", action="store_true")
    rr.set_defaults(fn=_cmd_replay)
    fz = sub.add_parser("falsify", help="search static worlds (start, joint steps, walls, spheres, capsules) for a "
                                        "violation of the limits the config's DSM guards; a results folder like a sweep's")
    fz.add_argument("config", help="scenario TOML file, e.g. configs/exp3.toml (its controller and plant are judged)")
    fz.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. erg.e_term=3.0")
    fz.add_argument("--n", type=int, default=256, help="rollouts (worlds) in all (default 256)")
    fz.add_argument("--method", choices=["random", "cmaes", "ce"], default="random",
                    help="random: world i from (seed, i); cmaes: an adversary minimising the guarded plant margin "
                         "(with --people: the harm's score); ce: the cross-entropy method, with --people only")
    fz.add_argument("--seed", type=int, default=0)
    fz.add_argument("--ranges", metavar="FILE", help="TOML file narrowing the ranges worlds are drawn in "
                                                    "(erg_jax.batch.adversary.falsify.RANGES; e.g. configs/falsify/ranges.toml)")
    fz.add_argument("--chunk", type=int, help="rollouts per compiled call (default: 16 on a CPU, as many as fit on an accelerator; "
                                          "cmaes: one population)")
    fz.add_argument("--population", type=int, help="cmaes: worlds per generation (default Hansen's 4 + 3 ln d; "
                                                   "a wide one suits an accelerator)")
    fz.add_argument("--robot", choices=["nominal", "true"], default=None,
                    help="nominal (the default for static worlds): the plant is the robot the controller models (its "
                         "link radii, no latency), what a guarantee is about; true (always with --people): the "
                         "config's [plant.robot] (physical capsules, friction)")
    fz.add_argument("--people", action="store_true",
                    help="search people and model error (the person's 13 coordinates and the [mismatch] draws) "
                         "instead of static worlds, on the config's own scene, for --event")
    fz.add_argument("--event", choices=list(_EVENTS), default="robot_moving_first_contact",
                    help="with --people: the harm searched for (its score is minimised; default "
                         "robot_moving_first_contact, the safety case's count)")
    fz.add_argument("--mismatch", choices=["realistic", "none"], default=None,
                    help="the model error drawn with each person or world (the REALISTIC preset, or none; default: "
                         "realistic with --people, none for static worlds, where it needs --robot true)")
    fz.add_argument("--mismatch-seed", type=int, default=0, help="the seed of the model-error draws")
    fz.add_argument("--tuned", metavar="FILE", help="control with this tuned.toml's setting (before any --set)")
    fz.add_argument("--out", help="results folder (default: results/falsify/<name>-<method>-seed<S>-n<N>)")
    fz.add_argument("--resume", action="store_true", help="complete an interrupted run, keeping its finished chunks")
    fz.add_argument("--force", action="store_true", help="replace an existing results folder")
    fz.set_defaults(fn=_cmd_falsify)
    es = sub.add_parser("estimate", help="estimate how often a setting harms a person drawn with realistic model error "
                                         "(adaptive importance sampling, or plain Monte Carlo), with an interval")
    es.add_argument("config", help="scenario TOML file, e.g. configs/exp6.toml (its scene and controller; its scripted "
                                   "person replaced by sampled people)")
    es.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value")
    es.add_argument("--tuned", metavar="FILE", help="control with this tuned.toml's setting (before any --set)")
    es.add_argument("--event", default="robot_moving_first_contact", choices=list(_EVENTS),
                    help="the harm whose probability is estimated (default robot_moving_first_contact, the safety "
                         "case's count; a plain run reports every harm beside it)")
    es.add_argument("--method", choices=["ce", "mc"], default="ce",
                    help="ce: adaptive importance sampling by the cross-entropy method (unbiased, with its effective "
                         "sample size); mc: plain Monte Carlo (exact Clopper-Pearson interval)")
    es.add_argument("--n", type=int, default=256, help="rollouts per stage (ce) or in all (mc); default 256")
    es.add_argument("--stages", type=int, default=4, help="ce: adaptation stages at most before the final one")
    es.add_argument("--seed", type=int, default=0)
    es.add_argument("--mismatch", choices=["realistic", "none"], default="realistic",
                    help="the model error drawn with each person (default: the REALISTIC preset)")
    es.add_argument("--mismatch-seed", type=int, default=0, help="the seed of the model-error draws")
    es.add_argument("--chunk", type=int, help="rollouts per compiled call (default 16 on a CPU)")
    es.add_argument("--out", help="results folder (default: results/estimate/<name>-<event>-<method>-seed<S>-n<N>)")
    es.add_argument("--resume", action="store_true", help="complete an interrupted run, keeping its finished stages")
    es.add_argument("--force", action="store_true", help="replace an existing results folder")
    es.set_defaults(fn=_cmd_estimate)
    tu = sub.add_parser("tune", help="search the controller's knobs for a tuning problem and export the result")
    tu.add_argument("problem", nargs="?", help="tuning problem TOML, e.g. sweeps/exp6-tune.toml")
    tu.add_argument("--revalidate", metavar="DIR",
                    help="measure a finished tuning result's chosen setting and the base setting on validation "
                         "motions again (this erg_jax's metrics and statistics; PROBLEM.toml's motions if given, "
                         "else the folder's own problem); rewrites DIR/best.json and tuned.toml")
    tu.add_argument("--out", help="results folder (default: results/tune/<name>)")
    tu.add_argument("--force", action="store_true", help="replace the results folder (and start an interrupted run again)")
    tu.add_argument("--resume", action="store_true",
                    help="complete an interrupted run from its results folder: the finished generations and "
                         "adversaries (its chunks/) are not evaluated again")
    tu.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None)
    tu.set_defaults(fn=_cmd_tune)
    from erg_jax.app.cli import franka as franka_cli

    dr = sub.add_parser("drive", help="run the simulated arm in real time through the single-instance controller, "
                                      "the ERG beside the 1 kHz loop")
    franka_cli.add_drive_arguments(dr)
    dr.set_defaults(fn=franka_cli.cmd_drive)
    franka_cli.add_franka_parser(sub)
    ex_ = sub.add_parser("export", help="write a config's controller as a tuned.toml for Controller.from_file")
    ex_.add_argument("config")
    ex_.add_argument("--out", required=True)
    ex_.add_argument("--set", action="append", metavar="KEY=VALUE")
    ex_.set_defaults(fn=_cmd_export)
    from erg_jax.batch.guide.context import SENSING_RANGE

    gd = sub.add_parser("guide", help="the paper's eight tuning guidelines as measurements, in order: guide.html and "
                                      "tuned.toml (resumes an interrupted run in --out)")
    gd.add_argument("config", help="scenario TOML, e.g. configs/exp6.toml (a [human] section for the obstacle steps)")
    gd.add_argument("--people", type=int, default=None, help="training people per measurement (default: the budget's)")
    gd.add_argument("--mismatch", default="realistic", help="model-error preset of the measurements and the "
                                                           "validation: realistic (erg_jax.sim.mismatch.REALISTIC) or none")
    gd.add_argument("--budget", default="small", help="small (this CPU, ≤ 20 min) or full (a GPU)")
    gd.add_argument("--prefer", default="balanced", help="step 1: fast, balanced (default), soft, or a weight w in "
                                                        "[0, 1] of settling time against flange stiffness")
    gd.add_argument("--sensing-range", type=float, default=SENSING_RANGE,
                    help=f"step 7: the stated sensing range, m (default {SENSING_RANGE}): a larger ζ is refused")
    gd.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value")
    gd.add_argument("--out", help="results folder (default results/guide/<config name>-<budget>)")
    gd.add_argument("--force", action="store_true", help="start again in a folder that holds another guide run")
    gd.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None)
    gd.set_defaults(fn=_cmd_guide)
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
