"""Repeated warnings summarised: one line every few seconds with a count, not thousands.

``RepeatSummary`` is a ``logging.Filter`` for a handler. Warnings (and worse)
are grouped by where they come from (logger and message template, not the
numbers filled in): the first of a group passes, the next ones within
``interval_s`` are counted and held back, and the first one after the interval
passes with the count of those held back:
``... (and 311 more like it in the last 5.0 s)``. Records below
WARNING pass untouched. Nothing is summarised away for good: a count that
never gets a next line is written by ``flush()`` (called at shutdown).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

#: How long a group's repeats are held back before the next line reports them (s).
DEFAULT_INTERVAL_S = 5.0


@dataclass
class _Group:
    window_start: float
    held: int = 0
    last: logging.LogRecord | None = field(default=None, repr=False)


class RepeatSummary(logging.Filter):
    """Pass one warning of a kind per ``interval_s``; the next says how many were held back."""

    def __init__(
        self,
        interval_s: float = DEFAULT_INTERVAL_S,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        self.interval_s = interval_s
        self._clock = clock
        self._groups: dict[tuple[str, str], _Group] = {}
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        """Keep ``record`` (maybe with a count appended) or hold it back."""
        if record.levelno < logging.WARNING:
            return True
        key = (record.name, str(record.msg))
        now = self._clock()
        with self._lock:
            group = self._groups.get(key)
            if group is None:
                self._groups[key] = _Group(window_start=now)
                return True
            if now - group.window_start < self.interval_s:
                group.held += 1
                group.last = record
                return False
            held, span = group.held, now - group.window_start
            self._groups[key] = _Group(window_start=now)
        if held:
            _append(record, f" (and {held} more like it in the last {span:.1f} s)")
        return True

    def flush(self) -> list[logging.LogRecord]:
        """The held-back counts as records (the last of each group, with its count); resets."""
        out = []
        with self._lock:
            for group in self._groups.values():
                if group.held and group.last is not None:
                    record = group.last
                    held = group.held - 1
                    if held:
                        _append(record, f" (and {held} more like it before it)")
                    out.append(record)
            self._groups.clear()
        return out


def _append(record: logging.LogRecord, text: str) -> None:
    record.msg = f"{record.getMessage()}{text}"
    record.args = None


def install(handler: logging.Handler, interval_s: float = DEFAULT_INTERVAL_S) -> RepeatSummary:
    """Summarise ``handler``'s repeated warnings; returns the filter (``flush`` it at exit)."""
    summary = RepeatSummary(interval_s)
    handler.addFilter(summary)
    return summary


def flush_into(summary: RepeatSummary, handler: logging.Handler) -> None:
    """Write the counts ``summary`` still holds through ``handler`` (at shutdown)."""
    for record in summary.flush():
        handler.handle(record)
