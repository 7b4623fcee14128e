"""Is a trial's record whole? The check the study runs before a trial is rated.

A trial's record is whole when

- it ended normally (status ``ok``) and its end was recorded (the ``trial_end``
  event, which carries the samples the loop handed to the trial's recorder and
  the ticks it missed meanwhile);
- every one of those samples is committed (the trial proper, ``before_start``
  false), numbered 0, 1, ... without a hole;
- their count is consistent with the duration and the missed ticks: the
  samples and the missed ticks together fill the span from the first to the
  last sample at the trial's control rate, within ``COUNT_TOLERANCE`` ticks;
- no two consecutive samples are more than ``MAX_GAP_S`` apart: in loop time,
  and in a rehearsal whose clock ran N times faster than the wall (the end's
  ``clock_speed``), N times that in loop time, i.e. ``MAX_GAP_S`` of the wall;
- the trial's metrics were computed (``trials.samples_count`` set) from all of
  those samples.

``check_record`` reads the database only (one query for the samples' count,
numbering and largest gap); it never changes anything. Each problem is one
sentence for the experimenter; none of them says anything about alpha.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Final

from sqlalchemy import Engine, false, func, select

from backend.storage.models import Event, SampleRow, Trial
from backend.vocabulary import EventKind, TrialStatus

#: Longest time between two consecutive samples of a whole record (s, loop time).
MAX_GAP_S: Final = 0.100
#: How far the samples plus the missed ticks may be from the span's ticks (ticks).
COUNT_TOLERANCE: Final = 2


@dataclass(frozen=True)
class RecordCheck:
    """The outcome of ``check_record``: whole, or the problems found (in words)."""

    trial_id: int
    problems: tuple[str, ...] = ()
    #: What was measured: committed samples, the loop's report, the largest gap (s) ...
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def whole(self) -> bool:
        """No problem found."""
        return not self.problems

    def to_json(self) -> dict[str, Any]:
        """For the panel."""
        return {
            "trial_id": self.trial_id,
            "whole": self.whole,
            "problems": list(self.problems),
            "figures": self.figures,
        }


def check_record(engine: Engine, trial_id: int) -> RecordCheck:
    """Check trial ``trial_id``'s record (see the module docstring)."""
    with engine.connect() as conn:
        trial = conn.execute(select(Trial).where(Trial.id == trial_id)).mappings().first()
        if trial is None:
            return RecordCheck(trial_id, (f"trial {trial_id} has no record",))
        end = conn.scalar(
            select(Event.detail)
            .where(Event.trial_id == trial_id, Event.kind == EventKind.TRIAL_END)
            .order_by(Event.id.desc())
            .limit(1)
        )
        speed = end.get("clock_speed") if isinstance(end, dict) else None
        speed = float(speed) if isinstance(speed, (int, float)) and speed >= 1.0 else 1.0
        max_gap_s = MAX_GAP_S * speed
        s = SampleRow
        prev_t = func.lag(s.t).over(order_by=s.tick)
        steps = (
            select(s.tick.label("tick"), (s.t - prev_t).label("dt"))
            .where(s.trial_id == trial_id, s.before_start == false())
            .subquery()
        )
        row = conn.execute(
            select(
                func.count(),
                func.min(steps.c.tick),
                func.max(steps.c.tick),
                func.max(steps.c.dt),
                func.count().filter(steps.c.dt > max_gap_s),
            )
        ).one()
        gap_at = None
        if row[3] is not None and row[3] > max_gap_s:
            gap_at = conn.scalar(
                select(steps.c.tick).where(steps.c.dt == row[3]).order_by(steps.c.tick).limit(1)
            )
    committed, first_tick, last_tick, max_gap, n_gaps = int(row[0]), *row[1:4], int(row[4])
    problems: list[str] = []
    figures: dict[str, Any] = {
        "committed_samples": committed,
        "max_gap_ms": None if max_gap is None else round(float(max_gap) * 1e3, 1),
        "max_gap_allowed_ms": round(max_gap_s * 1e3, 1),
        "duration_s": trial["duration_s"],
        "metrics_samples": trial["samples_count"],
    }
    status = trial["status"]
    if status != TrialStatus.OK:
        problems.append(f"the trial did not end normally (status {status})")
    reported = missed = None
    if not isinstance(end, dict):
        problems.append("the trial's end was not recorded")
    else:
        reported, missed = end.get("samples"), end.get("missed_ticks")
        figures.update(reported_samples=reported, missed_ticks=missed)
        if isinstance(reported, int) and committed < reported:
            problems.append(
                f"only {committed} of the {reported} samples the loop recorded are committed"
            )
        elif isinstance(reported, int) and committed > reported:
            problems.append(f"{committed} samples are committed, the loop recorded {reported}")
    if committed and (first_tick != 0 or last_tick != committed - 1):
        problems.append(
            f"its samples are not numbered without a hole: {committed} samples, "
            f"ticks {first_tick} to {last_tick}"
        )
    duration = trial["duration_s"]
    rate = trial["control_rate_hz"]
    if duration is not None and rate and committed:
        expected = round(float(duration) * float(rate)) + 1
        have = committed + (missed if isinstance(missed, int) else 0)
        figures["expected_ticks"] = expected
        if abs(have - expected) > COUNT_TOLERANCE:
            problems.append(
                f"{committed} samples and {missed or 0} missed ticks do not fill its "
                f"{duration:.3f} s at {rate:g} Hz ({expected} ticks)"
            )
    if max_gap is not None and max_gap > max_gap_s:
        bound = f"at most {max_gap_s * 1e3:.0f} ms" + (
            f" of loop time, {MAX_GAP_S * 1e3:.0f} ms of the wall at {speed:g}x"
            if speed > 1
            else ""
        )
        more = f", and {n_gaps - 1} more" if n_gaps > 1 else ""
        problems.append(
            f"a gap of {max_gap * 1e3:.0f} ms in its samples (before tick {gap_at}; {bound}){more}"
        )
    if trial["samples_count"] is None:
        problems.append("its metrics were not computed")
    elif trial["samples_count"] != committed:
        problems.append(
            f"its metrics count {trial['samples_count']} samples, {committed} are committed"
        )
    elif committed == 0:
        problems.append("it has no samples")
    return RecordCheck(trial_id, tuple(problems), _finite(figures))


def _finite(figures: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v)
        for k, v in figures.items()
    }
