"""erg_jax: tune a trajectory-based Explicit Reference Governor for a Franka Panda by measurement.

Modules, one per stage: ``robot`` (numbers and MuJoCo model), ``dynamics``
(the controller's internal model), ``geometry``, ``navigation``, ``dsm``,
``governor``, ``plant``, ``human`` (body and motion sampler), ``recorded``
(motion files), ``ik``, ``scenarios`` (pose references), ``simulate``,
``metrics``, ``report``, ``studies``, ``config``, ``cli``, ``bench``.
"""

import os as _os


def _xla_cpu_workaround() -> None:
    """jaxlib < 0.11's CPU fusion emitters compile MJX's kinematics into very slow
    code (measured here: an mjx.step ~8 ms instead of ~0.5 ms, a 1.5 s MJX
    rollout 12 s instead of 0.17 s). Turn them off unless the user set XLA_FLAGS
    themselves or asked us not to. jaxlib 0.11 fixed it and removed the flag
    (setting it there aborts). Only effective before JAX's first computation.
    """
    if _os.environ.get("ERG_JAX_KEEP_XLA_FLAGS") or "xla_cpu_use_fusion_emitters" in _os.environ.get("XLA_FLAGS", ""):
        return
    try:
        from importlib.metadata import version

        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no jaxlib metadata: leave XLA alone
        return
    if (major, minor) < (0, 11):
        _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()


_xla_cpu_workaround()

__version__ = "0.1.0"
