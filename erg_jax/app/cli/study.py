"""``erg-jax study``: seeded comparisons, each a JSON file in results/studies/ and a table printed."""

from __future__ import annotations

import json
import pathlib

import erg_jax.app.cli.options as options
from erg_jax.errors import InputError
from erg_jax.output import results_folder

__all__ = ["add_parser", "cmd_study"]


def add_parser(sub) -> None:
    st = sub.add_parser("study", help="obstacle-motion: the static and velocity obstacle models of the DSM on seeded "
                                      "intrusions; exp2-mismatch: Exp 2's wall on a realistically mismatched robot")
    st.add_argument("which", choices=["obstacle-motion", "exp2-mismatch", "certification", "importance-ceiling"],
                    help="the study: obstacle-motion, exp2-mismatch, certification (what the certified terminal set "
                         "costs) or importance-ceiling (what importance sampling could save, from a plain run)")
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
    st.add_argument("--out", metavar="DIR", default=str(results_folder("study")),
                    help="the folder the study's JSON file is written to (default: %(default)s)")
    st.set_defaults(fn=cmd_study)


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


def cmd_study(args) -> int:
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
            options.write_json(path, {**table, "complete": complete, **provenance.stamp()})

        table = studies.certification(people=args.n, seed=args.seed, variants=variants, exp1_window=args.exp1_window,
                                      done=done, on_variant=save)
        if args.update_repeats:  # the update's time beside each variant, in the same run
            from erg_jax.app.bench import controller as bench_controller

            for name, over in variants.items():
                if "update" in table["variants"][name]:
                    continue  # kept from the interrupted run
                row = bench_controller.controller_latency(args.update_repeats, "float64", overrides=tuple(over))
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
        options.write_json(path, table)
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
        options.write_json(path, table)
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
    options.write_json(path, table)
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


