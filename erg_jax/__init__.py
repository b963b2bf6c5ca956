"""erg_jax: tune a trajectory-based Explicit Reference Governor for a Franka Panda by measurement.

Layers, data flowing down the list (a module imports only from its own layer and
those above it in this list; ``tests/test_layers.py`` reads the imports and
enforces it; the deployment layer needs the control law only):

base (any layer may use them)
  ``errors``      the root exception ErgJaxError and its kinds
  ``fields``      declarative tables of settings: default, bounds, unit, doc per key
  ``files``       atomic writes of files and folders
  ``memo``        values made once per key and kept: the one cache of experiments and compiled functions
  ``provenance``  versions, git commit, device, date of a result
control law, ``erg_jax.law`` (one arm, pure functions on frozen pytrees)
  ``robot``       the Panda's published numbers and its MuJoCo model
  ``settings``    every knob of the controller as one table; ControllerSettings → Params
  ``params``      the traced Params and Obstacles, the static LawStructure
  ``dynamics``    the controller's internal model: kinematics, Jacobians, M, C q̇, g
  ``fused``       the prediction's closed-loop step in element-wise scalar form (one arm per lane)
  ``kernel``      the prediction scan as one Pallas kernel (a block of arms per program, state in registers)
  ``geometry``    closest points, signed distances, quaternions
  ``navigation``  the navigation field ρ (attraction and repulsion)
  ``certificate`` the certified terminal set Γ(q_v): levels of V inside the constraints
  ``dsm``         the trajectory prediction and the dynamic safety margin Δ
  ``governor``    PD+g and the discrete q_v update
  ``tracking``    obstacle velocity from sensed positions
  ``ik``          flange-pose inverse kinematics
  ``tracing``     the law's pure helpers jitted, so a trace reuses their jaxprs
simulation, ``erg_jax.sim`` (the world the law is judged in)
  ``plant``       the simulated robot: MuJoCo's step in JAX, or MJX
  ``physics``     the rollout's 1 kHz plant step in element-wise scalar form (one arm per lane)
  ``human``       the person's body and its seeded motion sampler
  ``recorded``    motion files
  ``mismatch``    model error (payload, friction, latency, sensing) drawn per scenario
  ``scenarios``   pose references (plate, pick and place) turned into joint targets
  ``rollout``     one closed loop: World (traced), RolloutShape (static), Record
  ``metrics``     reductions of a Record: violations, contacts, performance
config, ``erg_jax.config``
  ``schema``      the config file's sections as tables; Config, load, validate
  ``assemble``    a Config made into an Experiment (people, references, plant)
batch, ``erg_jax.batch`` (many rollouts)
  ``evaluate``    metrics of P parameter sets × S scenarios, chunked and sharded
  ``knobs``       the knobs a sweep or a tuning problem may vary
  ``limits``      which violation columns a constraint set counts
  ``stats``       rates with exact intervals, means with t-intervals
  ``cube``        points of the unit cube (uniform, Sobol, per-index streams) every search draws
  ``sections``    the file sections sweeps, tuning problems and falsifier runs share
  ``progress``    the progress line of a long run
  ``cmaes``       CMA-ES on the unit cube (the cmaes library), a population per batched call
  ``ranking``     constraints first (Deb's rules), then the objective
  ``store``       a results folder: manifest, fingerprint, chunks, and the one resumable runner
  ``report``      a sweep's plots, best settings and worst rollouts
  ``worlds``      static worlds as points of the unit cube: layout, ranges, admissible generator
  ``sweep``       sweep files and their run
  ``people``      people and model error as points of one unit cube, and the harms' scores there
  ``falsify``     static worlds, or people and model error, searched (random, CMA-ES) for a harm
  ``importance``  rare rates on the cube: adaptive importance sampling by the cross-entropy method
  ``estimate``    erg-jax estimate: how often a setting harms someone, with its interval
  ``replay``      one stored rollout of a results folder re-simulated from its manifest
  ``problem``     tuning problems: the file format and its validation
  ``refine``      gradient refinement of a tuning result (Adam through the rollouts)
  ``racing``      a candidate's evidence grown only while it can still win: exact bounds, F-Race elimination
  ``tune``        tuning problems searched (CMA-ES / Sobol), validated, exported
  ``guide_budget``  how much the guide measures: candidates, people, draws and worlds per ``--budget``
  ``guide_measure``  the steps' shared measurements: q_v's chattering, PD step responses, flange stiffness, update time
  ``guide_context``  the guide's scenarios per role and the knobs fixed so far; candidates evaluated there
  ``guide_steps`` the paper's eight tuning guidelines as steps: candidates, measurement, selection rule
  ``guide_validate``  the guide's choice against the config's, on unseen people and model error; the summary rows
  ``guide_page``  the guide's figures and its self-contained guide.html
  ``guide``       ``erg-jax guide``: the steps in order, resumable from state.json, then validation and outputs
deployment, ``erg_jax.deploy`` (what runs next to a robot)
  ``export``      tuned.toml: write and load a chosen setting
  ``mujoco_prediction``  the controller's prediction as a MuJoCo C rollout (its fast path on a CPU)
  ``controller``  the single-instance controller (torque at 1 kHz, update at 100 Hz)
  ``scheduling``  the loop's OS facts: SCHED_FIFO priority, JAX's CPU dispatch, context switches, CPU steal
  ``timing``      a run's timing statistics: percentiles, histograms, overruns the ERG caused, their rate test
  ``erg_process`` the ERG in a child process, handed over through shared memory (a sequence lock)
  ``realtime``    the 1 kHz torque loop with the 100 Hz ERG beside it (thread, process, inline, deterministic)
  ``drive``       ``erg-jax drive``: a plant in wall-clock time through that loop, and its timing log
  ``franka``      a Panda through pylibfranka (and a simulated one), the ERG beside the torque loop
application, ``erg_jax.app``
  ``cli``         the ``erg-jax`` command
  ``runs``        ``erg-jax run``: one rollout's results folder, time series and plot
  ``page``        the self-contained HTML report of a sweep
  ``viz``         rerun recordings of the worst rollouts
  ``bench``       the benchmarks' harness: timing, peak memory, a result's header and its file in results/bench/
  ``workloads``   the benchmarks' data: Exp 6's config, start pose and person, the sweep workload, the layouts
  ``bench_erg``   ``bench --workload erg``: the ERG update and Exp 1 rollouts, single and vmapped
  ``bench_sweep`` ``bench --workload sweep``: the evaluator's throughput against a loop of single rollouts
  ``bench_controller``  ``bench --workload controller`` and ``certification``: the single-instance controller
  ``bench_layout``  ``bench --workload layout``: the compiled layouts side by side
  ``bench_prediction``  ``bench --workload prediction``: the DSM's prediction alone, in each form
  ``bench_compile``  ``bench --workload compile``: a first call's trace, lowering and compile, side by side
  ``peers``       the internal model's dynamics beside mjx.forward and frax (``bench --workload peers``)
  ``hlo``         XLA's optimized HLO read as a table of its loops (kernels per iteration)
  ``profile``     where the evaluator's time goes on a GPU (kernels, flops, bytes)
  ``studies``     seeded comparisons (``erg-jax study``)
  ``franka_cli``  ``erg-jax drive`` and ``erg-jax franka``: arguments and commands

The public API, importable from the top (lazily: importing erg_jax starts no JAX):

  ``load_config(path, overrides=())`` → Config;   ``build(cfg)`` → Experiment
  ``rollout(params, world, key, shape)`` → Record; ``summarize(record, ...)`` → metrics
  ``evaluate(ex, params, tracks, keys)`` → metrics [P, S];  ``with_people(ex, keys)``
  ``Controller`` (``Controller.from_file("tuned.toml")``); ``export_tuned(settings, path)``,
  ``load_tuned(path)``; ``ErgJaxError``, ``ConfigError``.
"""

import os as _os

from erg_jax.errors import ConfigError, ErgJaxError


def _xla_cpu_workaround() -> None:
    """An XLA:CPU default of the jaxlib releases this project supports is turned off,
    unless the user set the flag in XLA_FLAGS themselves or set ERG_JAX_KEEP_XLA_FLAGS.
    Only effective before JAX's first computation.

    * jaxlib < 0.11's fusion emitters compile MJX's kinematics into very slow code
      (measured here: an mjx.step ~8 ms instead of ~0.5 ms, a 1.5 s MJX rollout 12 s
      instead of 0.17 s). jaxlib 0.11 fixed it and removed the flag (setting it there aborts).
    """
    if _os.environ.get("ERG_JAX_KEEP_XLA_FLAGS"):
        return
    try:
        from importlib.metadata import version

        v = tuple(int(x) for x in version("jaxlib").split(".")[:3])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: leave XLA alone
        return
    flags = _os.environ.get("XLA_FLAGS", "")
    add = []
    if v[:2] < (0, 11) and "xla_cpu_use_fusion_emitters" not in flags:
        add.append("--xla_cpu_use_fusion_emitters=false")
    if add:
        _os.environ["XLA_FLAGS"] = " ".join([flags, *add]).strip()


_xla_cpu_workaround()

__version__ = "0.1.0"

#: public name → (module, attribute), imported on first use
_PUBLIC = {
    "load_config": ("erg_jax.config", "load"),
    "build": ("erg_jax.config", "build"),
    "with_people": ("erg_jax.config", "with_people"),
    "rollout": ("erg_jax.sim.rollout", "rollout"),
    "summarize": ("erg_jax.sim.metrics", "summarize"),
    "evaluate": ("erg_jax.batch.evaluate", "evaluate"),
    "Controller": ("erg_jax.deploy.controller", "Controller"),
    "export_tuned": ("erg_jax.deploy.export", "export"),
    "load_tuned": ("erg_jax.deploy.export", "load"),
}

__all__ = ["ConfigError", "ErgJaxError", *_PUBLIC]


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        module, attr = _PUBLIC[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'erg_jax' has no attribute {name!r}")
