"""The replay's clock: play, pause, scrub and speed over a trial's time line.

Replay time runs from 0 (the first sample) to ``duration_s`` (the longest
trial shown). While playing it advances ``speed`` times as fast as the wall
clock; at the end it stops there (paused). Seeking sets it exactly (clamped to
the time line) and keeps playing or paused as it was. The wall clock is a
function, so tests drive it by hand.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Final

#: Speeds the replay offers (1 = as recorded).
SPEEDS: Final[tuple[float, ...]] = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0)
MIN_SPEED: Final = 0.01
MAX_SPEED: Final = 100.0


class ReplayClock:
    """Replay time over ``[0, duration_s]`` (thread-safe). Starts paused at 0."""

    def __init__(self, duration_s: float, *, wall: Callable[[], float] = time.monotonic) -> None:
        d = float(duration_s)
        if not (math.isfinite(d) and d >= 0.0):
            raise ValueError(f"duration_s must be a finite number >= 0, got {duration_s!r}")
        self.duration_s = d
        self._wall = wall
        self._lock = threading.Lock()
        self._t = 0.0  # replay time at _since (wall), while playing; the time when paused
        self._since = wall()
        self._playing = False
        self._speed = 1.0

    def _now_locked(self) -> float:
        if not self._playing:
            return self._t
        t = self._t + (self._wall() - self._since) * self._speed
        if t >= self.duration_s:  # the end: stop there
            self._t = self.duration_s
            self._playing = False
            return self._t
        return t

    @property
    def t(self) -> float:
        """Replay time now (s from the first sample)."""
        with self._lock:
            return self._now_locked()

    @property
    def playing(self) -> bool:
        """Whether time runs (False once the end is reached)."""
        with self._lock:
            self._now_locked()
            return self._playing

    @property
    def speed(self) -> float:
        """Replay seconds per wall second."""
        return self._speed

    def set_speed(self, speed: float) -> None:
        """Run ``speed`` times as fast as recorded, from now on."""
        s = float(speed)
        if not (math.isfinite(s) and MIN_SPEED <= s <= MAX_SPEED):
            raise ValueError(f"speed must be in [{MIN_SPEED}, {MAX_SPEED}], got {speed!r}")
        with self._lock:
            self._t = self._now_locked()
            self._since = self._wall()
            self._speed = s

    def play(self) -> None:
        """Let time run; from the start again when at the end."""
        with self._lock:
            t = self._now_locked()
            if t >= self.duration_s:
                t = 0.0
            self._t = t
            self._since = self._wall()
            self._playing = self.duration_s > 0.0

    def pause(self) -> None:
        """Stop time where it is."""
        with self._lock:
            self._t = self._now_locked()
            self._playing = False

    def toggle(self) -> bool:
        """Play when paused, pause when playing; whether it plays now."""
        if self.playing:
            self.pause()
        else:
            self.play()
        return self.playing

    def seek(self, t: float) -> float:
        """Jump to replay time ``t`` (clamped to the time line); the time set."""
        x = float(t)
        if math.isnan(x):
            raise ValueError("cannot seek to NaN")
        with self._lock:
            self._now_locked()
            self._t = min(max(x, 0.0), self.duration_s)
            self._since = self._wall()
            return self._t
