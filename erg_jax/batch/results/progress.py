"""The progress line of a long run: chunks done, seconds per chunk, time left."""

from __future__ import annotations

import sys
import time

import numpy as np

__all__ = ["Progress"]


class Progress:
    """``[#####     ] chunk 3/10  2.41 s/chunk  ETA 17 s`` on ``stream``, rewritten in place.

    ``total`` chunks of which ``done`` were finished before (a resume); the rate is the
    median of this run's chunks after its first (which pays the compilation)."""

    def __init__(self, total: int, done: int = 0, stream=sys.stderr, width: int = 30):
        self.total, self.done, self.stream, self.width = total, done, stream, width
        self.t0, self.times = time.perf_counter(), []

    def step(self, seconds: float) -> None:
        """One more chunk finished, in ``seconds``."""
        self.done += 1
        self.times.append(seconds)
        per = float(np.median(self.times[1:] if len(self.times) > 1 else self.times))
        left = (self.total - self.done) * per
        bar = "#" * int(self.width * self.done / max(self.total, 1))
        print(f"\r  [{bar:<{self.width}}] chunk {self.done}/{self.total}  {per:.2f} s/chunk  ETA {left:6.0f} s",
              end="" if self.done < self.total else "\n", file=self.stream, flush=True)
