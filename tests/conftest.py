"""Strict test configuration: float64 available, no silent rank promotion; the declared
test dependencies that are not Python packages."""

import os
import shutil

import erg_jax  # noqa: F401  (first: sets XLA's CPU flags before JAX starts)
import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# JAX's persistent compilation cache, shared by the xdist workers: many tests build the same
# experiment (same config, same shapes) again, and XLA compiles dominate the suite. Measured on
# 2 loaded cores, tests/test_tune.py alone: 892 s without it, 464 s starting empty, 238 s warm.
# Keyed by the computation and the versions, so it cannot serve a stale executable;
# ERG_JAX_TEST_CACHE=off turns it off, another value is the folder.
_CACHE = os.environ.get("ERG_JAX_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "jax"))
if _CACHE != "off":
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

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
