"""``erg-jax bench``: the benchmarks, each writing its JSON file to results/bench/."""

from __future__ import annotations

import pathlib

from erg_jax.errors import InputError
from erg_jax.output import results_folder

__all__ = ["add_parser", "cmd_bench"]


def add_parser(sub) -> None:
    b = sub.add_parser("bench", help="measure the ERG update and batched rollouts; write results/bench/")
    b.add_argument("--out", metavar="DIR", default=str(results_folder("bench")),
                   help="the folder each benchmark's JSON file is written to (default: %(default)s)")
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
                        "a first call's trace, lowering, compile and run, at XLA's default level and level 0, "
                        "a fresh process per row")
    b.add_argument("--layouts", default=None,
                   help="layout: comma-separated names among lu, cholesky, elementwise, kernel, physics, "
                        "kernel/elementwise, kernel/kernel (default: all; on a CPU all but the Pallas kernels' three, which "
                        "run in interpret mode there)")
    from erg_jax.law.params import PREDICTION_FORMS
    from erg_jax.sim.step import FORMS as PHYSICS_FORMS

    b.add_argument("--forms", default="array",
                   help="sweep: comma-separated plant.prediction_form values measured one after the other "
                        f"({', '.join(PREDICTION_FORMS)}; default array), each optionally with '/' and a "
                        f"plant.physics_form ({', '.join(PHYSICS_FORMS)}), e.g. kernel/kernel")
    b.add_argument("--duration", type=lambda s: [float(x) for x in s.split(",")], default=None,
                   help="rollout length (s) for --workload sweep (default 10; comma-separated lengths are measured "
                        "one after the other into one file), layout (default 1) and compile (default 0.3)")
    b.add_argument("--metrics", default="running",
                   help="sweep: comma-separated forms of the evaluator's metrics measured side by side: running "
                        "(reductions in the rollout's scan, what evaluate runs; default) and record (each rollout's "
                        "record stacked, then summarized)")
    b.set_defaults(fn=cmd_bench)


def cmd_bench(args) -> int:
    from erg_jax.app.bench import harness as bench, compile as bench_compile, controller as bench_controller, erg as bench_erg, layout as bench_layout, prediction as bench_prediction, sweep as bench_sweep, peers

    backends = bench.plant_backends(args.backends)  # a named error before anything compiles
    if args.batch is not None and any(b < 1 for b in args.batch):
        raise InputError("--batch", ",".join(map(str, args.batch)), "must be positive batch sizes, comma-separated")
    if args.duration is not None and len(args.duration) > 1 and args.workload != "sweep":
        raise InputError("--duration", ",".join(f"{d:g}" for d in args.duration),
                         f"--workload {args.workload} takes one rollout length (several: --workload sweep only)")
    one = None if args.duration is None else args.duration[0]
    if args.workload == "compile":
        bench_compile.main(out_dir=pathlib.Path(args.out), rounds=2 if args.quick else 3, duration=one or 0.3)
        return 0
    if args.workload == "certification":
        bench_controller.certification_main(out_dir=pathlib.Path(args.out), repeats=200 if args.quick else 1000)
        return 0
    if args.workload == "layout":
        bench_layout.main(out_dir=pathlib.Path(args.out), batches=args.batch, repeats=200 if args.quick else 1000,
                          duration=one or 1.0, names=args.layouts.split(",") if args.layouts else None)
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
                         duration=args.duration or [10.0], forms=tuple(args.forms.split(",")),
                         metrics_forms=tuple(args.metrics.split(",")))
        return 0
    bench_erg.main(
        out_dir=pathlib.Path(args.out),
        quick=args.quick,
        batches=args.batch,
        rollout_backends=backends,
        mjx_duration=args.mjx_duration,
    )
    return 0


