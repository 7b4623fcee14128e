"""The thread that feeds the 3D displays from the control side's latest state.

:class:`ViewPublisher` wakes at ``rate_hz`` (default 60), takes one
:class:`~backend.view.frame.ViewFrame` through the callable it was given, and
hands it to each display (:meth:`backend.view.displays.Display.apply`). It
shares the GIL with the 500 Hz control loop, so each frame's Python work is kept
small: a frame identical to the last one is skipped outright, the displays send
only what moved (one ``atomic()`` batch each), the pose path avoids viser's slow
setters, and nothing here takes a lock the control loop holds. Each frame's
update time goes into a bounded ring (:meth:`ViewPublisher.frame_update_ms`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from backend.view.frame import ViewFrame, frame_from_twin

__all__ = ["FrameSink", "ViewFrame", "ViewPublisher", "frame_from_twin"]

log = logging.getLogger(__name__)

MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 60.0
DEFAULT_RATE_HZ = 60.0
#: After this many logged failures, only every ``_LOG_EVERY``-th is logged (with its count).
_LOG_FIRST = 5
_LOG_EVERY = 100


class FrameSink(Protocol):
    """Something that shows frames (both displays are)."""

    def apply(self, frame: ViewFrame) -> bool:
        """Show ``frame``; return whether anything was sent."""
        ...


class ViewPublisher:
    """A daemon thread that takes a frame through ``get_frame`` at ``rate_hz`` and shows it.

    ``get_frame()`` returns the newest :class:`ViewFrame`, or None when there is
    nothing to show yet; it must not block (read the control loop's ``latest``, do
    not wait on it). Returning the very same frame object again skips the update.
    ``sinks`` are the displays. ``ring_size`` bounds the timing history.
    """

    def __init__(
        self,
        get_frame: Callable[[], ViewFrame | None],
        sinks: Sequence[FrameSink],
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        ring_size: int = 2048,
        name: str = "view-publisher",
    ) -> None:
        if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
            raise ValueError(
                f"rate_hz must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}"
            )
        if ring_size < 1:
            raise ValueError(f"ring_size must be at least 1, got {ring_size!r}")
        self.get_frame = get_frame
        self.sinks = tuple(sinks)
        self.rate_hz = float(rate_hz)
        self.name = name
        self._ring = np.zeros(int(ring_size))
        self._cpu_ring = np.zeros(int(ring_size))
        self._ring_next = 0
        self._ring_count = 0
        self._ring_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last: ViewFrame | None = None
        #: Frames shown (at least one display sent something).
        self.frames = 0
        #: Wake-ups with nothing to show (no frame, the same frame, or nothing moved).
        self.skipped = 0
        #: Wake-ups that raised (logged; the thread carries on).
        self.errors = 0
        #: Wake-ups that came a whole period or more late (the thread does not burst to catch up).
        self.overruns = 0

    # -- lifecycle -------------------------------------------------------------------

    @property
    def last_frame(self) -> ViewFrame | None:
        """The last frame every display was handed (None before the first)."""
        return self._last

    @property
    def running(self) -> bool:
        """Whether the thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start the thread (once)."""
        if self._thread is not None:
            raise RuntimeError(f"{self.name} was already started; make a new ViewPublisher")
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        log.info(
            "%s: publishing at %g Hz to %d display(s)", self.name, self.rate_hz, len(self.sinks)
        )

    def stop(self, timeout: float = 2.0) -> None:
        """Ask the thread to end and join it (at most ``timeout`` s); idempotent."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
            if thread.is_alive():
                log.warning("%s did not stop within %.1f s", self.name, timeout)

    def __enter__(self) -> ViewPublisher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        deadline = time.perf_counter()
        while not self._stop.is_set():
            self.publish_once()
            deadline += period
            delay = deadline - time.perf_counter()
            if delay < -period:  # a whole period late: start afresh rather than burst
                self.overruns += 1
                deadline = time.perf_counter()
                delay = 0.0
            if delay > 0.0:
                self._stop.wait(delay)

    # -- one frame -------------------------------------------------------------------

    def publish_once(self) -> bool:
        """Take one frame and show it (what the thread does each period).

        Returns whether anything was sent. Never raises: a failure is logged and
        counted in :attr:`errors`.
        """
        t0 = time.perf_counter()
        c0 = time.thread_time()
        try:
            frame = self.get_frame()
            if frame is None or frame is self._last:
                self.skipped += 1
                return False
            sent = False
            for sink in self.sinks:
                sent = sink.apply(frame) or sent
                time.sleep(0)  # release the GIL: a waiting control tick goes first
            self._last = frame
        except Exception:
            self.errors += 1
            n = self.errors
            if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
                log.exception("%s: a frame failed (%d failure(s) so far)", self.name, n)
            return False
        if not sent:
            self.skipped += 1
            return False
        self.frames += 1
        self._record((time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3)
        return True

    def _record(self, ms: float, cpu_ms: float) -> None:
        with self._ring_lock:
            self._ring[self._ring_next] = ms
            self._cpu_ring[self._ring_next] = cpu_ms
            self._ring_next = (self._ring_next + 1) % self._ring.size
            self._ring_count = min(self._ring_count + 1, self._ring.size)

    def frame_update_ms(self) -> dict[str, float | int]:
        """Update time of the recent frames that sent something (ms): p50, p95, max, count.

        Wall time (``perf_counter``), which includes waiting for the GIL; ``cpu_p50``
        and ``cpu_p95`` are this thread's own CPU time per frame (``thread_time``).
        ``count`` is how many frames the figures cover (at most the ring size);
        ``frames``, ``skipped``, ``errors`` and ``overruns`` are the totals so far.
        The percentiles are NaN before the first frame.
        """
        with self._ring_lock:
            values = self._ring[: self._ring_count].copy()
            cpu = self._cpu_ring[: self._ring_count].copy()
        stats: dict[str, float | int] = {
            "count": int(values.size),
            "p50": math.nan,
            "p95": math.nan,
            "max": math.nan,
            "cpu_p50": math.nan,
            "cpu_p95": math.nan,
        }
        if values.size:
            p50, p95 = np.percentile(values, (50, 95))
            c50, c95 = np.percentile(cpu, (50, 95))
            stats.update(p50=float(p50), p95=float(p95), max=float(values.max()))
            stats.update(cpu_p50=float(c50), cpu_p95=float(c95))
        stats.update(
            frames=self.frames, skipped=self.skipped, errors=self.errors, overruns=self.overruns
        )
        return stats
