"""Where a result came from: versions, git commit, device (and its tag in file names), date."""

from __future__ import annotations

import datetime
import importlib.metadata
import pathlib
import platform
import re
import subprocess
import sys

__all__ = ["PACKAGES", "versions", "git_commit", "device_info", "device_tag", "now_utc", "stamp"]

PACKAGES = ("erg_jax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "optax", "rerun-sdk")


def versions(packages=PACKAGES) -> dict:
    """Python, the platform and the installed version of each of ``packages`` (None if absent)."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in packages:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_commit() -> dict:
    root = pathlib.Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
        )
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": dirty if commit else None}


def device_info() -> dict:
    import jax

    dev = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import os

    return {
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
    }


def device_tag(dev: dict) -> str:
    """The device part of a result's file name, from :func:`device_info`'s dict: the device
    kind in lower case (``nvidia-h100-80gb-hbm3``), with ``x<N>`` for N accelerators
    (``<card>x<N>``, e.g. ``nvidia-h100-80gb-hbm3x8``; forced CPU devices are one CPU)."""
    kind = re.sub(r"[^A-Za-z0-9]+", "-", dev["device_kind"]).strip("-").lower() or dev["backend"]
    n = int(dev.get("device_count") or 1)
    return f"{kind}x{n}" if dev["backend"] != "cpu" and n > 1 else kind


def now_utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def stamp() -> dict:
    """How a result was obtained, as every results file of every command records it:
    ``versions``, ``git`` (commit, and whether the tree was dirty), ``device``, ``date`` (UTC)."""
    return {"versions": versions(), "git": git_commit(), "device": device_info(), "date": now_utc()}
