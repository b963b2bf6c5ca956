"""The one root exception of erg_jax, and its kinds."""

from __future__ import annotations

__all__ = ["ErgJaxError", "ConfigError"]


class ErgJaxError(Exception):
    """Root of every error erg_jax raises on purpose."""


class ConfigError(ErgJaxError, ValueError):
    """A configuration value is unknown, malformed or out of its allowed range.

    The message always names the key, the value and what is allowed.
    """

    def __init__(self, key: str, value, allowed: str, source: str | None = None):
        self.key = key
        self.value = value
        self.allowed = allowed
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key} = {value!r}: {allowed}")
