"""Process settings a command applies at its entry, before JAX starts: nothing here runs on
``import erg_jax``. The ``erg-jax`` command and the test suite call :func:`xla_flags`; a
program that imports the library and runs the MJX plant on a CPU with jaxlib < 0.11 may call
it too, first thing. The ``erg-jax`` command also calls :func:`compilation_cache`, so that a
second run (a resume, the same sweep again) loads its compiled programs instead of compiling.
"""

from __future__ import annotations

import os
import pathlib
import sys

__all__ = ["xla_flags", "compilation_cache", "cache_folder", "CACHE_VARIABLE"]

#: the variable that turns the command line's compilation cache off ("off") or names its folder
CACHE_VARIABLE = "ERG_JAX_CACHE"


def xla_flags(environ=os.environ) -> list[str]:
    """Turn off an XLA:CPU default of the jaxlib releases before 0.11, unless ``XLA_FLAGS``
    already names it or ``ERG_JAX_KEEP_XLA_FLAGS`` is set; return the flags added.

    jaxlib < 0.11's CPU fusion emitters compile MJX's kinematics into slow code (measured on a
    2-core CPU: an ``mjx.step`` ~8 ms instead of ~0.5 ms). jaxlib 0.11 fixed it and removed the
    flag, where setting it aborts, so it is added for older releases only. It takes effect only
    before JAX's first computation.
    """
    if environ.get("ERG_JAX_KEEP_XLA_FLAGS"):
        return []
    try:
        from importlib.metadata import version

        v = tuple(int(x) for x in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: leave XLA alone
        return []
    flags = environ.get("XLA_FLAGS", "")
    add = []
    if v < (0, 11) and "xla_cpu_use_fusion_emitters" not in flags:
        add.append("--xla_cpu_use_fusion_emitters=false")
    if add:
        environ["XLA_FLAGS"] = " ".join([flags, *add]).strip()
    return add


def cache_folder(environ=os.environ, no_cache: bool = False) -> pathlib.Path | None:
    """The folder of the command line's persistent compilation cache, or None where it is off.

    Off with ``no_cache`` (``erg-jax --no-cache``) or ``ERG_JAX_CACHE=off``; another value of
    ``ERG_JAX_CACHE`` is the folder. Else, where ``JAX_COMPILATION_CACHE_DIR`` is set (JAX's
    own setting, e.g. the test suite's for the commands it starts), that folder; else
    ``erg_jax/jax`` in the user's cache folder: ``$XDG_CACHE_HOME``, or ``~/.cache``.
    """
    if no_cache:
        return None
    chosen = environ.get(CACHE_VARIABLE, "").strip()
    if chosen.lower() == "off":
        return None
    if chosen:
        return pathlib.Path(chosen).expanduser()
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return pathlib.Path(environ["JAX_COMPILATION_CACHE_DIR"])
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "erg_jax" / "jax"


def compilation_cache(environ=os.environ, no_cache: bool = False) -> pathlib.Path | None:
    """Turn JAX's persistent compilation cache on in :func:`cache_folder` (or off), for this
    process and the processes it starts; return the folder (None: off).

    JAX keys each entry by the program, its compile options and the versions of jax and
    jaxlib, so a cache never serves an executable of other code. Programs that compile in
    under JAX's threshold (``jax_persistent_cache_min_compile_time_secs``, 1 s unless set) are
    not stored. Set before JAX starts, the environment carries it (``JAX_COMPILATION_CACHE_DIR``);
    where JAX has started already (a caller that imported it), its configuration is updated too.
    """
    folder = cache_folder(environ, no_cache)
    if folder is None:
        environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    else:
        environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_compilation_cache_dir", None if folder is None else str(folder))
    return folder
