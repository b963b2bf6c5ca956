"""Strict test configuration: float64 available, no silent rank promotion; the declared
test dependencies that are not Python packages."""

import os
import shutil
import sys

# XLA:CPU's backend code generation without LLVM's optimisation, for the whole suite and its child
# processes (``ERG_JAX_TEST_XLA_OPT=default`` keeps XLA's default). The HLO is the product's,
# optimised by XLA's passes as always; only LLVM's optimisation of the generated code is off, as
# flax does for its slow tests. The suite is bound by compiling (three quarters of the workers'
# time) and runs most programs once on a few states: measured 2026-12-24 on this 2-core machine,
# the Exp 5 evaluator's chunk compiles in 4.9 s instead of 10.6 s and runs about 4x slower.
# IEEE arithmetic at either level (no fast-math); results may differ in the last bits where LLVM
# contracts a multiply-add, which is what exposed two derivatives that were NaN by rounding
# (dsm._margin, scalar.min_of) and are now fixed at both levels.
if os.environ.get("ERG_JAX_TEST_XLA_OPT", "0") != "default" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

from erg_jax.runtime import xla_flags  # noqa: E402

xla_flags()  # as the erg-jax command does at its entry: before JAX starts

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# JAX's persistent compilation cache, shared by the xdist workers: many tests build the same
# experiment (same config, same shapes) again, and XLA compiles dominate the suite. Measured on
# 2 loaded cores, tests/batch/search/test_tune.py alone: 892 s without it, 464 s starting empty, 238 s warm.
# Keyed by the computation and the versions, so it cannot serve a stale executable;
# ERG_JAX_TEST_CACHE=off turns it off, another value is the folder.
_CACHE = os.environ.get("ERG_JAX_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "jax"))
if _CACHE != "off":
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    # and in the environment, so the tests' child processes (erg-jax sweeps, the sharded
    # evaluator on four host devices) share it: they compile what their test's process did
    os.environ.update(JAX_COMPILATION_CACHE_DIR=os.path.abspath(_CACHE), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.2")
# the erg-jax command's own cache (erg_jax.runtime.compilation_cache), in this process (cli.main) and
# in the commands the tests start: the suite's folder, or off with it; never the user's
os.environ["ERG_JAX_CACHE"] = os.path.abspath(_CACHE) if _CACHE != "off" else "off"

#: The files that take longest from an empty compilation cache, longest first (measured: a whole
#: run's ERG_JAX_TIMELINE from an empty ERG_JAX_TEST_CACHE, each file's tests summed). xdist's loadfile hands a
#: worker its next file when its current one is nearly done; by default it takes the files with
#: the most tests first, which left the long ones with few tests (test_studies, test_mjx_contact)
#: for the end, one worker running them while the other idled. Longest first, the two finish
#: together (pyproject: --no-loadscope-reorder keeps this order). The other files follow in
#: their usual order.
SLOWEST_FIRST = ("test_physics.py", "test_tune.py", "test_simulate.py", "test_studies.py", "test_rounds.py",
                 "test_readme.py", "test_sweep.py", "test_falsify.py", "test_evaluate.py", "test_people.py",
                 "test_forms.py", "test_human.py", "test_mjx_contact.py", "test_certificate.py", "test_kernel.py",
                 "test_guide.py", "test_controller.py", "test_precision.py", "test_viz.py", "test_cli_batch.py",
                 "test_mjx_batch.py", "test_plant.py", "test_mujoco_update.py", "test_mujoco_prediction.py",
                 "test_cli_deploy.py", "test_mismatch.py", "test_contact.py", "test_ik.py", "test_streaming.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order


@pytest.fixture
def default_opt_env() -> dict:
    """The environment of a child process that compiles at XLA's default optimisation level: for
    the few tests whose programs run long rather than compile (a study of many rollouts runs about
    4x slower at level 0), and that compare nothing bit for bit with the tests' own level-0 programs.
    This checkout on its path; the compilation cache as the tests'."""
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_backend_optimization_level" not in f)
    return {**os.environ, "XLA_FLAGS": flags, "ERG_JAX_TEST_XLA_OPT": "default",
            "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))}


#: Headless browsers the HTML report's test can drive (Debian's package `chromium`;
#: ERG_JAX_BROWSER names another executable).
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


@pytest.fixture(scope="session")
def browser() -> str:
    """The headless Chromium the page test renders with, found once; the test is skipped,
    with the reason, where there is none (``apt-get install chromium`` on Debian)."""
    given = os.environ.get("ERG_JAX_BROWSER")
    if given:
        exe = shutil.which(given)
        if exe is None:
            pytest.fail(f"ERG_JAX_BROWSER = {given!r}: no such executable")
        return exe
    for name in BROWSERS:
        exe = shutil.which(name)
        if exe:
            return exe
    pytest.skip(f"no headless Chromium on PATH (looked for {', '.join(BROWSERS)}; on Debian: "
                f"apt-get install chromium, or set ERG_JAX_BROWSER)")


# ---------------------------------------------------------------- the suite's compilations, counted
# Every distinct compiled program costs this 2-core suite seconds (XLA's CPU compiles are single-
# threaded): the summary at the end says how many there were and what they cost, so a change that
# adds compiles is seen. Counted per xdist worker (jax.monitoring) and summed by the controller.
_COMPILES = {"compiles": 0, "compile_s": 0.0, "cache_hits": 0, "trace_s": 0.0, "lower_s": 0.0}


def _on_duration(event: str, seconds: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _COMPILES["compiles"] += 1
        _COMPILES["compile_s"] += seconds
    elif event == "/jax/core/compile/jaxpr_trace_duration":
        _COMPILES["trace_s"] += seconds
    elif event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        _COMPILES["lower_s"] += seconds


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _COMPILES["cache_hits"] += 1


# ERG_JAX_COMPILE_LOG=FOLDER: one line per traced or compiled program (test, stage, program,
# seconds) in FOLDER/compiles-<pid>.tsv, to find which tests pay for which compiles.
if os.environ.get("ERG_JAX_COMPILE_LOG"):
    import logging
    import re

    class _CompileLog(logging.Handler):
        _PATTERN = re.compile(r"Finished (tracing|jaxpr to MLIR module conversion|XLA compilation)(?: of)? "
                              r"(.*?)(?: for jit)? in ([0-9.]+) sec")

        def __init__(self, folder: str):
            super().__init__(logging.DEBUG)
            os.makedirs(folder, exist_ok=True)
            self._file = open(os.path.join(folder, f"compiles-{os.getpid()}.tsv"), "a", buffering=1)

        def emit(self, record):
            m = self._PATTERN.search(record.getMessage())
            if m:
                test = os.environ.get("PYTEST_CURRENT_TEST", "-").rsplit(" ", 1)[0]
                self._file.write(f"{test}\t{m.group(1).split()[0]}\t{m.group(2)}\t{m.group(3)}\n")

    _handler = _CompileLog(os.environ["ERG_JAX_COMPILE_LOG"])
    for _name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.pjit"):
        logging.getLogger(_name).setLevel(logging.DEBUG)
        logging.getLogger(_name).addHandler(_handler)
        logging.getLogger(_name).propagate = False

jax.monitoring.register_event_duration_secs_listener(_on_duration)
jax.monitoring.register_event_listener(_on_event)
_TOTALS = dict.fromkeys(_COMPILES, 0)


def pytest_sessionfinish(session):
    if hasattr(session.config, "workeroutput"):  # an xdist worker: hand the counts to the controller
        session.config.workeroutput["compiles"] = dict(_COMPILES)


def pytest_testnodedown(node, error):
    for k, v in getattr(node, "workeroutput", {}).get("compiles", {}).items():
        _TOTALS[k] += v


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """An xdist worker ends here, without the interpreter's teardown: its results, exit status
    and compile counts are with the controller already (the "workerfinished" event is sent in
    pytest_sessionfinish), and freeing the ~1,800 programs a worker compiled took 10 s of the
    suite's end (measured 2026-12-25: workers finished 10.5 s before the controller). The
    controller waits for its workers' processes to exit; with -n 0 nothing changes."""
    if hasattr(config, "workerinput"):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


def pytest_terminal_summary(terminalreporter):
    t = _TOTALS if any(_TOTALS.values()) else _COMPILES  # with -n 0 the counts are this process's
    terminalreporter.write_line(
        f"XLA: {t['compiles']} compilations ({t['cache_hits']} of them from the persistent cache) taking "
        f"{t['compile_s']:.0f} s; tracing {t['trace_s']:.0f} s, lowering {t['lower_s']:.0f} s (summed over workers)")


# ERG_JAX_TIMELINE=FILE: each test's worker, start and end (seconds since the epoch), one line each, to see how the
# two workers' files line up and how long one idles at the end (SLOWEST_FIRST's order).
if os.environ.get("ERG_JAX_TIMELINE"):
    import time as _time

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        start = _time.time()
        yield
        with open(os.environ["ERG_JAX_TIMELINE"], "a") as f:
            f.write(f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}\t{start:.2f}\t{_time.time():.2f}\t{item.nodeid}\n")
