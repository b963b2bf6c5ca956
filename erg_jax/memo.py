"""Values made once per key and kept: the one cache of built experiments and compiled functions.

Compiling is what costs on a CPU (XLA's compiles are single-threaded), and JAX's tracing
caches are per function object: a runner that builds a new experiment or a new jitted
closure for the same inputs compiles again. Every such object is made through a
:class:`Memo` keyed on what determines it, where identity matters (an ``id()`` in the key) the
objects are named as ``owners``: they are held with the value, so their ids cannot be reused
while it is cached, and a hit is only a hit for those very objects.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["Memo"]


class Memo:
    """The ``size`` most recently made values, by key."""

    def __init__(self, size: int = 8):
        self.size = size
        self._store: dict[Hashable, tuple[tuple, Any]] = {}

    def get(self, key: Hashable, make: Callable[[], Any], *owners) -> Any:
        """The value of ``key``, made by ``make()`` the first time (and again if ``owners``, the
        objects whose ids the key holds, are not the ones it was made for)."""
        hit = self._store.get(key)
        if hit is not None and len(hit[0]) == len(owners) and all(a is b for a, b in zip(hit[0], owners)):
            return hit[1]
        value = make()
        if key not in self._store and len(self._store) >= self.size:
            self._store.pop(next(iter(self._store)))
        self._store[key] = (owners, value)
        return value

    def clear(self) -> None:
        self._store.clear()

    def __len__(self) -> int:
        return len(self._store)
