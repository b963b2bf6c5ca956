"""Strict test configuration: float64 available, no silent rank promotion; the declared
test dependencies that are not Python packages."""

import os
import shutil

import erg_jax  # noqa: F401  (first: sets XLA's CPU flags before JAX starts)
import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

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
