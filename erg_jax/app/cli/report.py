"""``erg-jax report`` (the best settings and the worst rollouts of a results folder) and
``erg-jax viz`` (rerun recordings of its worst rollouts)."""

from __future__ import annotations

import pathlib

from erg_jax.errors import InputError

__all__ = ["add_parser", "cmd_report", "cmd_viz"]


def add_parser(sub) -> None:
    rp = sub.add_parser("report", help="the best settings and worst rollouts of a sweep (or falsify) results folder",
                        description="Summarise a sweep's or falsifier's results folder: the best parameter sets "
                                    "under the stated safety constraints (with exact intervals), the worst rollouts "
                                    "with the command that re-simulates each, links to its recordings. Prints "
                                    "Markdown and writes DIR/report.md (with --html also DIR/report.html).")
    rp.add_argument("dir", help="a results folder of erg-jax sweep or erg-jax falsify")
    rp.add_argument("--max-robot-moving-rate", type=float, default=0.0, metavar="R",
                    help="the largest rate of rollouts with the robot moving into a person that a best setting may "
                         "have, in [0, 1] (default 0)")
    rp.add_argument("--max-energy-rate", type=float, default=0.0, metavar="R",
                    help="the largest rate of rollouts with a contact over the ISO/TS 15066 energy limit that a "
                         "best setting may have, in [0, 1] (default 0)")
    rp.add_argument("--all-kinds", action="store_true",
                    help="count a violation of every static limit, also those the base config's DSM does not guard")
    rp.add_argument("--top", type=int, default=5, metavar="K",
                    help="how many best settings, and worst rollouts per metric, to list (default 5)")
    rp.add_argument("--html", action="store_true",
                    help="also write DIR/report.html: one self-contained page (plots, tables, links to recordings)")
    rp.set_defaults(fn=cmd_report)

    vz = sub.add_parser("viz", help="rerun recordings (.rrd) of the worst rollouts of a results folder by one metric",
                        description="Re-simulate the worst rollouts of a results folder by one metric and write a "
                                    "rerun recording (.rrd) of each, checked against the stored metrics; the "
                                    "folder's report.md and report.html, where they exist, are written again to "
                                    "link them.")
    vz.add_argument("dir", help="a results folder of erg-jax sweep, falsify or estimate")
    vz.add_argument("--worst", type=int, default=3, metavar="K", help="how many rollouts (default 3)")
    vz.add_argument("--by", default="min_distance", metavar="METRIC",
                    help="metric of metrics.parquet to rank by (lowest first for min_* and margins, else highest; "
                         "default min_distance)")
    vz.add_argument("--out", metavar="DIR", help="folder for the .rrd files (default DIR/viz, which the reports link)")
    vz.add_argument("--spawn", action="store_true",
                    help="open the recordings in the rerun viewer where one is available")
    vz.set_defaults(fn=cmd_viz)


def _check(args) -> None:
    for name, value in (("--max-robot-moving-rate", args.max_robot_moving_rate),
                        ("--max-energy-rate", args.max_energy_rate)):
        if not 0.0 <= value <= 1.0:
            raise InputError(name, value, "must be a rate in [0, 1]")
    if args.top < 1:
        raise InputError("--top", args.top, "must be an integer >= 1")


def cmd_report(args) -> int:
    from erg_jax.batch.results import report

    _check(args)
    constraints = dict(max_robot_moving_rate=args.max_robot_moving_rate, max_energy_rate=args.max_energy_rate,
                       all_kinds=args.all_kinds, top=args.top)
    print(report.markdown(args.dir, **constraints))
    print(f"wrote {pathlib.Path(args.dir) / 'report.md'}")
    if args.html:
        from erg_jax.app import page

        print(f"wrote {page.write(args.dir, **constraints)}")
    return 0


def cmd_viz(args) -> int:
    from erg_jax.app import viz

    if args.worst < 1:
        raise InputError("--worst", args.worst, "must be an integer >= 1")
    entries = viz.viz(args.dir, args.by, args.worst, out=args.out, spawn=args.spawn)
    bad = [e for e in entries if not e["match"]]
    print(f"wrote {len(entries)} recording(s) to {pathlib.Path(args.out) if args.out else pathlib.Path(args.dir) / 'viz'}/"
          + (f"; {len(bad)} did not reproduce the stored metrics (said in each recording)" if bad else ""))
    return 0
