"""Repeated warnings become one line every few seconds, and every one is still counted."""

from __future__ import annotations

import logging
import re

from hypothesis import given
from hypothesis import strategies as st

from backend.control.loop import RealTimeClock
from backend.log_summary import RepeatSummary


def _record(
    msg: str, *args: object, level: int = logging.WARNING, name: str = "x"
) -> logging.LogRecord:
    return logging.LogRecord(name, level, __file__, 1, msg, args, None)


def _count(record: logging.LogRecord) -> int:
    """1 for the line itself, plus the repeats it reports."""
    found = re.search(r"\(and (\d+) more like it", record.getMessage())
    return 1 + (int(found.group(1)) if found else 0)


def test_a_flood_of_late_ticks_is_a_line_every_interval():
    now = [0.0]
    summary = RepeatSummary(5.0, clock=lambda: now[0])
    kept = []
    for i in range(2440):  # two minutes of 'late: skipped' at rehearsal speed 8
        now[0] = i * (120.0 / 2440)
        record = _record("loop %s: skipped %d tick(s)", f"{i % 7}.00 ms late", 1)
        if summary.filter(record):
            kept.append(record)
    kept += summary.flush()
    assert len(kept) <= 120.0 / 5.0 + 2
    assert sum(_count(r) for r in kept) == 2440
    assert "more like it in the last" in kept[1].getMessage()


def test_other_warnings_and_info_lines_are_not_held_back():
    summary = RepeatSummary(5.0, clock=lambda: 0.0)
    assert summary.filter(_record("loop %s late", "1 ms"))
    assert not summary.filter(_record("loop %s late", "2 ms"))
    assert summary.filter(_record("writer lag %d ms", 300))  # another kind: its own line
    assert summary.filter(_record("loop %s late", "3 ms", name="other"))  # another logger
    assert all(summary.filter(_record("started %d", i, level=logging.INFO)) for i in range(50))


@given(
    gaps=st.lists(st.floats(0.0, 12.0, allow_nan=False), min_size=1, max_size=300),
    interval=st.floats(0.1, 10.0, allow_nan=False),
)
def test_no_warning_is_lost_in_a_summary(gaps: list[float], interval: float):
    now = [0.0]
    summary = RepeatSummary(interval, clock=lambda: now[0])
    kept = []
    for gap in gaps:
        now[0] += gap
        record = _record("late by %.1f", gap)
        if summary.filter(record):
            kept.append(record)
    kept += summary.flush()
    assert sum(_count(r) for r in kept) == len(gaps)
    passed_at_once = [r for r in kept if "before it" not in r.getMessage()]
    assert len(passed_at_once) <= 1 + sum(gaps) / interval + 1


def test_a_rehearsal_clock_says_lateness_in_its_own_terms():
    assert RealTimeClock().describe_lateness(0.010) == "10.00 ms late"
    said = RealTimeClock(speed=8.0).describe_lateness(0.010)
    assert said == "simulated clock behind by 0.010 s (1.25 ms of wall time at rehearsal speed 8)"
