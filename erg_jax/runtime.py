"""Process settings a command applies at its entry, before JAX starts: nothing here runs on
``import erg_jax``. The ``erg-jax`` command and the test suite call :func:`xla_flags`; a
program that imports the library and runs the MJX plant on a CPU with jaxlib < 0.11 may call
it too, first thing.
"""

from __future__ import annotations

import os

__all__ = ["xla_flags"]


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
