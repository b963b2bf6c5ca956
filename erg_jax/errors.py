"""The one root exception of erg_jax, and its kinds."""

from __future__ import annotations

__all__ = ["ErgJaxError", "ConfigError", "InputError", "NotReadyError", "ErgJaxWarning"]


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


class InputError(ErgJaxError, ValueError):
    """A value handed over at run time (an array given to the controller, a command-line
    choice, a constructor argument) is malformed or out of range.

    The message names the input, its value and what is allowed, as ConfigError's does.
    """

    def __init__(self, name: str, value, allowed: str):
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{name} = {value!r}: {allowed}")


class NotReadyError(ErgJaxError, RuntimeError):
    """An object was used before the call that sets it up (e.g. ``Controller.torque``
    before ``Controller.reset``); the message names the call to make first."""


class ErgJaxWarning(UserWarning):
    """A valid setting that gives up a guarantee (e.g. a certified terminal set with a
    discrete update that can overshoot it); the message names the keys and the fix."""
