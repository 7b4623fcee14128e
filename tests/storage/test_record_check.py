"""The record check before a survey, on SQLite and PostgreSQL: whole, or what is wrong."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import Engine, update

from backend.storage.models import Trial
from backend.storage.record_check import MAX_GAP_S, check_record
from backend.storage.repository import Repository
from backend.storage.writer import SampleWriter

from ._helpers import make_sample, new_trial

RATE_HZ = 500.0


def record(
    engine: Engine,
    times: Sequence[float],
    *,
    reported: int | None = None,
    missed: int = 0,
    finish: bool = True,
    before_start: int = 0,
) -> int:
    """A trial with samples at loop ``times`` (s), its end reporting ``reported`` samples.

    ``before_start`` armed ticks come first (numbered below 0, left out of the trial proper).
    """
    trial_id = new_trial(engine)
    with SampleWriter(engine, interval_s=0.01) as writer:
        recorder = writer.recorder_for(trial_id)
        for k in range(before_start):
            armed = make_sample(k, t=-1.0 + k * 0.002, before_start=True)
            armed.tick = k - before_start
            recorder.append(armed)
        for tick, t in enumerate(times):
            recorder.append(make_sample(tick, t=t))
        writer.add_event(
            "trial_end",
            {
                "status": "ok",
                "grasp_success": True,
                "samples": len(times) if reported is None else reported,
                "missed_ticks": missed,
            },
            trial_id=trial_id,
            t=times[-1] if times else 0.0,
        )
        assert writer.flush(10.0)
    if finish:
        Repository(engine).finish_trial(trial_id, "ok", True)
    return trial_id


def ticks(n: int, start: float = 0.0) -> list[float]:
    return [start + k / RATE_HZ for k in range(n)]


def test_a_whole_record_passes(engine: Engine) -> None:
    trial_id = record(engine, ticks(1500), before_start=20)
    check = check_record(engine, trial_id)
    assert check.whole, check.problems
    assert check.figures["committed_samples"] == 1500
    assert check.figures["reported_samples"] == 1500
    assert check.figures["max_gap_ms"] == 2.0


def test_missed_ticks_the_loop_reported_keep_a_record_whole(engine: Engine) -> None:
    # 30 ticks missed in one stall of 62 ms: the samples and the missed ticks fill the span.
    times = ticks(700) + ticks(800, start=(700 + 30) / RATE_HZ)
    check = check_record(engine, record(engine, times, missed=30))
    assert check.whole, check.problems


def test_a_gap_longer_than_100_ms_is_found(engine: Engine) -> None:
    # 60 missed ticks (122 ms between two samples), reported by the loop: still a gap.
    times = ticks(700) + ticks(800, start=(700 + 60) / RATE_HZ)
    check = check_record(engine, record(engine, times, missed=60))
    assert not check.whole
    [problem] = check.problems
    assert "gap of 122 ms" in problem and "before tick 700" in problem
    assert check.figures["max_gap_ms"] > MAX_GAP_S * 1e3


def test_unreported_missing_ticks_do_not_fill_the_duration(engine: Engine) -> None:
    # 40 ticks (80 ms) missing and not reported as missed: the count does not add up.
    times = ticks(700) + ticks(800, start=(700 + 40) / RATE_HZ)
    check = check_record(engine, record(engine, times))
    assert not check.whole
    [problem] = check.problems
    assert "1500 samples and 0 missed ticks do not fill" in problem


def test_samples_the_loop_recorded_but_not_committed_are_found(engine: Engine) -> None:
    check = check_record(engine, record(engine, ticks(1200), reported=1500))
    assert not check.whole
    assert "only 1200 of the 1500 samples the loop recorded are committed" in check.problems


def test_missing_metrics_are_found(engine: Engine) -> None:
    trial_id = record(engine, ticks(1000), finish=False)
    with engine.begin() as conn:  # ended, but its metrics never computed
        conn.execute(update(Trial).where(Trial.id == trial_id).values(status="ok"))
    check = check_record(engine, trial_id)
    assert check.problems == ("its metrics were not computed",)


def test_a_trial_that_did_not_end_normally_or_has_no_end_is_not_whole(engine: Engine) -> None:
    trial_id = new_trial(engine)
    check = check_record(engine, trial_id)
    assert "the trial did not end normally (status running)" in check.problems
    assert "the trial's end was not recorded" in check.problems
    assert "its metrics were not computed" in check.problems
    assert check_record(engine, trial_id + 1000).problems == (
        f"trial {trial_id + 1000} has no record",
    )


def test_the_check_changes_nothing(engine: Engine) -> None:
    trial_id = record(engine, ticks(500), reported=600)
    before = Repository(engine).get_trial(trial_id)
    assert before is not None
    check_record(engine, trial_id)
    after = Repository(engine).get_trial(trial_id)
    assert after is not None
    assert (after.status, after.samples_count, after.duration_s) == (
        before.status,
        before.samples_count,
        before.duration_s,
    )
