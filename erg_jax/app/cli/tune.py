"""``erg-jax tune`` (search the knobs of a tuning problem, export the choice) and ``erg-jax export``
(a controller setting as a tuned.toml: from a config, a tuned file or a tuning results folder)."""

from __future__ import annotations

import json
import pathlib

import erg_jax.app.cli.options as options
from erg_jax.errors import ErgJaxError, InputError

__all__ = ["add_parser", "cmd_tune", "cmd_export"]


def add_parser(sub) -> None:
    tu = sub.add_parser("tune", help="search the controller's knobs for a tuning problem and export the result",
                        description="Search the free knobs of a tuning problem (CMA-ES or Sobol, constraints first), "
                                    "validate the choice on motions the search never saw and export it as "
                                    "tuned.toml. The problem's format: the docstring of erg_jax.batch.search.tune.")
    tu.add_argument("problem", nargs="?", help="tuning problem (TOML), e.g. sweeps/exp6-tune.toml")
    options.add_set(tu, "the problem's base config, after the problem's own overrides")
    tu.add_argument("--revalidate", metavar="DIR",
                    help="measure a finished tuning result's chosen setting and the base setting on validation "
                         "motions again (this erg_jax's metrics and statistics; PROBLEM.toml's motions if given, "
                         "else the folder's own problem); rewrites DIR/best.json and tuned.toml")
    options.add_out(tu, "results/tune/<name>")
    group = tu.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true",
                       help="complete an interrupted run from its results folder: the finished generations "
                            "and adversaries (its chunks/) are not evaluated again")
    group.add_argument("--force", action="store_true",
                       help="start again: replace the results folder (a complete or an interrupted run)")
    tu.add_argument("--backend", choices=["auto", "jax", "mjx"], default=None,
                    help="the plant's backend instead of the base config's plant.backend")
    tu.set_defaults(fn=cmd_tune)

    ex = sub.add_parser("export", help="write a controller setting as a tuned.toml for Controller.from_file",
                        description="Write a controller setting as a tuned.toml (the file Controller.from_file, "
                                    "erg-jax drive --tuned and erg-jax franka load). SOURCE is a scenario config, a "
                                    "tuned.toml, or a results folder holding one (erg-jax tune, erg-jax guide). A "
                                    "tuned file with no --set is already what export writes: it says where it is "
                                    "and writes nothing.")
    ex.add_argument("source", metavar="SOURCE",
                    help="a scenario config (TOML), a tuned.toml, or a folder with a tuned.toml (results/tune/<name>)")
    ex.add_argument("--out", metavar="FILE",
                    help="the tuned.toml to write (required for a config, or for a tuned file with --set)")
    options.add_set(ex, "the setting ([robot], [pd], [erg] keys)")
    ex.set_defaults(fn=cmd_export)


def _first_contact(v: dict) -> str:
    """' (k at the first contact)' of a validation row that has the plant-independent count (older
    best.json files have none)."""
    first = v.get("robot_moving_first_contact")
    return f" ({first['count']} at the first contact)" if first else ""


def cmd_tune(args) -> int:
    from erg_jax.batch.search import tune

    if args.revalidate:
        if args.set and not args.problem:
            raise InputError("--set", args.set, "with --revalidate needs the PROBLEM.toml to apply it to")
        pb = tune.load(args.problem, args.set or []) if args.problem else None
        res = tune.revalidate(args.revalidate, pb, backend=args.backend)
        pb = pb or tune.loads(json.loads((pathlib.Path(args.revalidate) / "manifest.json").read_text())["problem"],
                              res["problem_file"])
        out = pathlib.Path(args.revalidate)
    else:
        if not args.problem:
            raise ErgJaxError("tune: give a tuning problem (PROBLEM.toml), or --revalidate DIR")
        pb = tune.load(args.problem, args.set or [])
        out = options.out_folder(args.out, "tune", pb.name)
        try:
            res = tune.run(pb, out, force=args.force, resume=args.resume, backend=args.backend)
        except KeyboardInterrupt:
            return 130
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


def _tuned_source(source: pathlib.Path) -> pathlib.Path | None:
    """The tuned.toml that ``source`` is or holds, or None where it is a scenario config."""
    from erg_jax.deploy import export

    if source.is_dir():
        tuned = source / "tuned.toml"
        if not tuned.is_file():
            raise InputError("SOURCE", str(source), "is a folder without a tuned.toml (a tuning run with no feasible "
                             "candidate exports none); give a config, a tuned.toml or a folder that holds one")
        return tuned
    if not source.is_file():
        raise InputError("SOURCE", str(source), "must be an existing config, tuned.toml or results folder")
    return source if export.is_tuned(source) else None


def cmd_export(args) -> int:
    from erg_jax import provenance
    from erg_jax.deploy import export

    source = pathlib.Path(args.source)
    tuned = _tuned_source(source)
    sets = list(args.set or [])
    if tuned is not None and not sets:
        print(f"{tuned} is a tuned controller file already (schema {export.SCHEMA!r}): nothing to export; load it "
              f"with Controller.from_file({str(tuned)!r}) or erg-jax drive --tuned {tuned}"
              + ("" if args.out is None else f" (nothing written to {args.out}: copy it there, or give --set "
                                                 "to export a changed setting)"))
        return 0
    if args.out is None:
        raise InputError("--out", None, "required: the tuned.toml to write")
    stamp = {"git": provenance.git_commit(), "date": provenance.now_utc()}
    if tuned is not None:  # the tuned file's own provenance kept beside the new one
        settings = export.load(tuned, sets)
        prov = {"source": str(tuned), "overrides": sets, **stamp, "source_provenance": export.provenance_of(tuned)}
    else:
        from erg_jax import config as config_lib

        settings = config_lib.load(source, sets).controller
        prov = {"source": str(source), "overrides": sets, **stamp}
    path = export.export(settings, args.out, prov)
    print(f"wrote {path}")
    return 0
