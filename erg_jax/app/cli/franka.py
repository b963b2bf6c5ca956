"""``erg-jax drive`` and ``erg-jax franka``: the deployment commands' arguments and bodies.

    erg-jax drive CONFIG [--tuned FILE] [--duration S] [--log DIR] [--plant mujoco|jax]
                  [--erg-mode process|thread|inline|deterministic] [--priority auto|none|N]
                                                                  the simulated arm in real time
    erg-jax franka --tuned FILE (--robot-ip IP | --dry-run) [--duration S] [--config CONFIG | --target Q]
                   [--erg-mode process|thread|inline] [--priority auto|none|N] [--log DIR]
                                                                  a Panda through pylibfranka
"""

from __future__ import annotations

import argparse
import pathlib

import erg_jax.app.cli.options as options
from erg_jax.errors import InputError

__all__ = ["add_parser", "add_drive_arguments", "cmd_drive", "add_franka_parser", "cmd_franka"]


def add_parser(sub) -> None:
    """Add ``erg-jax drive`` and ``erg-jax franka`` to the subcommands ``sub``."""
    dr = sub.add_parser("drive", help="run the simulated arm in real time through the single-instance controller, "
                                      "the ERG beside the 1 kHz loop")
    add_drive_arguments(dr)
    dr.set_defaults(fn=cmd_drive)
    add_franka_parser(sub)


def _priority(text: str):
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: 'auto', 'none' or a SCHED_FIFO priority 1..99") from None


def add_drive_arguments(dr) -> None:
    """The ``drive`` subcommand's arguments (``dr``: its argparse parser)."""
    dr.add_argument("config", help="scenario TOML (plant, references, obstacles; and the controller unless --tuned)")
    dr.add_argument("--tuned", help="an exported tuned.toml to control with")
    dr.add_argument("--duration", type=float, default=3.0, help="seconds of wall-clock time")
    dr.add_argument("--log", metavar="DIR", help="folder for timing.json and loop.npz (default: none written)")
    options.add_set(dr)
    dr.add_argument("--erg-mode", choices=["process", "thread", "inline", "deterministic"], default="process",
                    help="process (default): the ERG in a child process (no GIL shared with the 1 kHz loop; it "
                         "compiles there first), its result applied one ERG period after the state it read, never "
                         "waited for; thread: the same in a thread of the loop's process (it shares the GIL: "
                         "measured, some ticks overrun while an update runs); inline: the update inside the 1 kHz loop, applied at "
                         "once (the old loop, for comparison); deterministic: as thread, but the loop waits for a "
                         "late update (exactly one period of delay: for comparisons with the evaluator)")
    dr.add_argument("--plant", choices=["mujoco", "jax"], default="mujoco",
                    help="the simulated arm: mujoco (default): MuJoCo C's step, ~15 µs and no JAX in the 1 kHz "
                         "path, as on a robot; jax: the evaluator's JAX plant (a jitted step, ~0.3 ms, whose XLA "
                         "work competes with the ERG's)")
    _add_prediction_argument(dr)
    dr.add_argument("--priority", type=_priority, default="auto",
                    help="SCHED_FIFO priority of the 1 kHz loop (the ERG thread one below), as libfranka's "
                         "kEnforce does: auto (80 where the OS allows it, else normal), none, or 1..99")


def _add_prediction_argument(parser) -> None:
    parser.add_argument("--prediction", choices=["jax", "mujoco"], default="jax",
                        help="where the ERG runs its 100-step prediction: jax (default): the law's own scan; mujoco: "
                             "MuJoCo C's rollout of the same closed loop (the same updates to ~1e-9, tested; about "
                             "1.5x faster on a 2-core CPU: docs/speed.md)")


def _scene(cfg, ex):
    """Per ERG update: the joint references and the obstacles (as numpy) of a built config."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from erg_jax.sim import rollout

    world, shape = ex.world, ex.shape
    refs = np.asarray(jax.vmap(lambda k: rollout.reference_at(world, k))(jnp.arange(shape.n_updates)))
    tracks = jax.tree.map(np.asarray, world.obstacles)
    obstacles = ([jax.tree.map(lambda x, k=k: x[k], tracks) for k in range(shape.n_updates)]
                 if shape.moving_obstacles else [tracks])
    return list(refs), obstacles


def cmd_drive(args) -> int:
    from erg_jax.deploy import scheduling

    scheduling.synchronous_cpu_dispatch()  # before JAX's first computation (see its docstring)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from erg_jax import config as config_lib
    from erg_jax.deploy.controller import Controller
    from erg_jax.deploy.drive import drive

    if not args.duration > 0:
        raise InputError("--duration", args.duration, "must be > 0 s")
    cfg = config_lib.load(args.config, args.set or [])
    prediction = getattr(args, "prediction", "jax")
    ctl = (Controller.from_file(args.tuned, prediction=prediction) if args.tuned
           else Controller(cfg.controller, prediction=prediction))
    ex = config_lib.build(cfg, backend="jax")
    refs, obstacles = _scene(cfg, ex)
    which = getattr(args, "plant", "jax")
    if which == "mujoco":
        from erg_jax.deploy import franka
        from erg_jax.law import settings as settings_lib

        arm = franka.MujocoArm(settings_lib.robot_config(cfg.plant["robot"]), np.asarray(cfg.scenario["q0"]),
                               float(cfg.plant["dt"]))
        step, state0 = arm.drive_step, arm.state
    else:
        plant = ex.world.plant
        step = jax.jit(lambda st, tau, obs: plant.step(st, jnp.asarray(tau, st.q.dtype), obs)[0])
        state0 = plant.init(ex.world.q0)
    print(f"erg-jax drive: {cfg.name} at {1 / cfg.plant['dt']:g} Hz wall-clock time for {args.duration:g} s, "
          f"controller from {args.tuned or args.config}, ERG {getattr(args, 'erg_mode', 'process')}, plant {which}")
    priority = getattr(args, "priority", None)
    if priority == "auto":
        priority = 80 if scheduling.fifo_allowed(80) else None
        if priority is None:
            print("  SCHED_FIFO refused by the OS: normal scheduling (other programs can delay the loop)")
    drive(ctl, step, state0, refs, obstacles, float(cfg.plant["dt"]), ex.shape.substeps,
          args.duration, pathlib.Path(args.log) if args.log else None, mode=getattr(args, "erg_mode", "process"),
          priority=priority)
    if args.log:
        print(f"wrote {args.log}/timing.json, loop.npz")
    return 0


def add_franka_parser(sub) -> None:
    """Add ``erg-jax franka`` to the subcommands ``sub`` (argparse's ``add_subparsers``)."""
    fr = sub.add_parser("franka", help="torque control of a Franka Panda through pylibfranka, the ERG in a thread "
                                       "beside the 1 kHz loop (--dry-run: a simulated Panda, no robot)")
    fr.add_argument("--tuned", required=True, help="the exported tuned.toml to control with")
    where = fr.add_mutually_exclusive_group(required=True)
    where.add_argument("--robot-ip", help="the robot's address (needs the franka extra: pip install -e '.[franka]')")
    where.add_argument("--dry-run", action="store_true",
                       help="no robot: the same loop against a simulated Panda (MuJoCo C) at 1 kHz wall-clock time")
    fr.add_argument("--duration", type=float, default=5.0, help="seconds of torque control")
    scene = fr.add_mutually_exclusive_group()
    scene.add_argument("--config", help="a scenario TOML whose references and static obstacles to follow (no [human]"
                                        " on a robot: people need perception); a dry run simulates its plant.robot "
                                        "from its q0")
    scene.add_argument("--target", type=lambda s: [float(x) for x in s.split(",")],
                       help="a joint target, 7 comma-separated values (rad), from 0.5 s on; default: hold the start")
    fr.add_argument("--erg-mode", choices=["process", "thread", "inline"], default="process",
                    help="process (default): the ERG in a child process beside the loop; thread: in a thread (it "
                         "shares the GIL, which pylibfranka's readOnce holds while it waits); inline: inside the "
                         "loop (overruns: for comparison only)")
    _add_prediction_argument(fr)
    fr.add_argument("--priority", type=_priority, default="auto",
                    help="SCHED_FIFO priority of the torque loop: auto (80 where allowed), none, or 1..99")
    fr.add_argument("--log", metavar="DIR", help="folder for franka.json (default: none written)")
    fr.set_defaults(fn=cmd_franka)


def cmd_franka(args) -> int:
    from erg_jax.deploy import scheduling

    scheduling.synchronous_cpu_dispatch()
    import numpy as np

    from erg_jax.deploy import franka
    from erg_jax.deploy.controller import Controller

    if not args.duration > 0:
        raise InputError("--duration", args.duration, "must be > 0 s")
    if args.target is not None and len(args.target) != 7:
        raise InputError("--target", args.target, "must be 7 joint angles (rad), comma-separated")
    ctl = Controller.from_file(args.tuned, prediction=getattr(args, "prediction", "jax"))
    refs = obstacles = simulated = None
    if args.config:
        from erg_jax import config as config_lib
        from erg_jax.law import settings as settings_lib

        cfg = config_lib.load(args.config)
        if cfg.human is not None and not args.dry_run:
            raise InputError("--config", args.config, "has a [human] section: a person's scripted motion is no "
                             "perception of a real one; use a config without [human] on a robot (or --dry-run)")
        ex = config_lib.build(cfg, backend="jax")
        refs, obstacles = _scene(cfg, ex)
        if args.dry_run:
            simulated = franka.SimulatedPanda(settings_lib.robot_config(cfg.plant["robot"]), np.asarray(cfg.scenario["q0"]),
                                              gravity_model=settings_lib.robot_config(ctl.settings.robot))
    franka.run(ctl, robot_ip=args.robot_ip, dry_run=args.dry_run, duration=args.duration, references=refs,
               obstacles=obstacles, target=args.target, simulated=simulated, mode=args.erg_mode,
               priority=args.priority, log_dir=pathlib.Path(args.log) if args.log else None)
    if args.log:
        print(f"wrote {args.log}/franka.json")
    return 0
