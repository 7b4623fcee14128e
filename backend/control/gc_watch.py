"""How long Python's garbage collections take, and on which thread: a cause of busy ticks.

A collection runs on whichever thread allocates past the collector's
threshold, and holds the GIL while it runs: a long one inside a control tick
makes the tick late (a *busy* missed tick), and one on any other thread makes
the control thread wait (a *waiting* one). ``GcWatch`` times every collection
through ``gc.callbacks`` (about a microsecond each) and logs the ones longer
than a control period.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from typing import Any

log = logging.getLogger(__name__)


class GcWatch:
    """Times each garbage collection per generation while installed (``with GcWatch():``)."""

    def __init__(self, *, warn_after_s: float = 0.002) -> None:
        self.warn_after_s = warn_after_s
        self.count: list[int] = []
        self.total_s: list[float] = []
        self.max_s: list[float] = []
        self.reset()
        self._started = 0.0

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._started = time.perf_counter()
            return
        took = time.perf_counter() - self._started
        generation = int(info["generation"])
        self.count[generation] += 1
        self.total_s[generation] += took
        self.max_s[generation] = max(self.max_s[generation], took)
        if took > self.warn_after_s:
            log.warning(
                "garbage collection of generation %d took %.1f ms on thread %s (%d collected)",
                generation,
                took * 1e3,
                threading.current_thread().name,
                info.get("collected", 0),
            )

    def reset(self) -> None:
        """Count from now on (the counters start again at zero)."""
        self.count = [0, 0, 0]
        self.total_s = [0.0, 0.0, 0.0]
        self.max_s = [0.0, 0.0, 0.0]

    def figures(self) -> dict[str, dict[str, float]]:
        """Per generation: collections, and their longest and total time (ms)."""
        return {
            f"gen{g}": {
                "count": self.count[g],
                "max_ms": round(self.max_s[g] * 1e3, 3),
                "total_ms": round(self.total_s[g] * 1e3, 3),
            }
            for g in range(3)
        }

    def __enter__(self) -> GcWatch:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)
