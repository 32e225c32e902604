"""A run's wall time, summed over the segments of a run resumed from checkpoints."""

from __future__ import annotations

import time


class Stopwatch:
    """Seconds since it started, plus those of earlier segments. ``share``: the number of runs the
    time is split between (a group of runs trained together charges each its share)."""

    def __init__(self, share: int = 1) -> None:
        self.earlier = 0.0                  # seconds of the segments before the last resume
        self.share = share
        self.started = time.perf_counter()

    def seconds(self) -> float:
        return self.earlier + (time.perf_counter() - self.started) / self.share

    def resume(self, earlier: float) -> None:
        """Go on from ``earlier`` seconds, counting from now."""
        self.earlier, self.started = earlier, time.perf_counter()
