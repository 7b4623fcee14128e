"""The record of a rated trial is checked before the tablet shows the questions about it.

Real trials on the twin (the scripted participant, rehearsal mode) on SQLite and
PostgreSQL; a broken record is made by damaging the stored trial the way a
stall, a lost batch or a failed close would leave it. The clock runs only
``SPEED`` times faster than the wall: at the other study tests' 8x a loaded
two-core machine stalls the loop and outruns the writer, and the records are
then not whole for real.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy import delete, func, select, update

from backend.control.loop import RealTimeClock
from backend.control.service import ControlService
from backend.robots.twin import TwinRobot
from backend.storage.models import Event, SampleRow, Trial
from backend.storage.store import DatabaseTrialStore
from backend.study.instruments import INSTRUMENTS
from backend.study.plan import draw_plan
from backend.study.service import ConflictError, StudyService, screen_key
from backend.study.store import StudyStore

from .test_study_service import (
    SEED,
    Rig,
    answers,
    enrol_and_start,
    events,
    jump,
    run_to_review,
    submit_screen,
)

SPEED = 2
TRIAL = "perception/round-1/trial-2"
SURVEY = "perception/round-1/survey"
REASON = "the record of the trial is not whole"


@pytest.fixture
def rig(db_url: str) -> Iterator[Rig]:
    store = DatabaseTrialStore.open(db_url)
    control = ControlService(
        TwinRobot(control_rate_hz=500.0),
        store,
        clock=RealTimeClock(speed=SPEED, spin_s=0.0),
        rehearsal=True,
    )
    study = StudyService(StudyStore(store.engine), control)
    control.start()
    r = Rig(store, control, study, [])
    try:
        yield r
    finally:
        r.stop()


def to_survey(rig: Rig, sid: int) -> int:
    """Run the round's second trial and confirm it: the session is at the round's survey."""
    view = run_to_review(rig, sid)
    trial_id = int(view["trial_id"])
    view = rig.study.act(sid, "confirm", success=bool(view["proposed_success"]))
    assert (view["step"]["id"], view["stage"]) == (SURVEY, "awaiting_tablet")
    return trial_id


def blocked(study: StudyService, sid: int, token: str, trial_id: int, words: str) -> None:
    """The survey is closed with ``words`` in the panel; the tablet waits; answers refused."""
    view = study.view(sid)
    check = view["record_check"]
    assert check["whole"] is False and check["rerun_step"] == TRIAL
    [trial] = check["trials"]
    assert trial["trial_id"] == trial_id and trial["whole"] is False
    assert any(words in p for p in trial["problems"]), trial["problems"]
    assert words in check["problem"] and "not whole" in view["guidance"]["headline"]
    assert view["actions"][0] == "rerun"
    assert study.tablet_screen(sid, token)["state"] == "waiting"
    instrument = draw_plan(SEED).step(SURVEY).instruments[0]
    with pytest.raises(ConflictError, match="not whole"):
        study.submit_answers(
            sid,
            token,
            screen_key(SURVEY, instrument),
            INSTRUMENTS[instrument].hash,
            answers(instrument),
        )
    assert study.store.answers(sid, SURVEY) == []


def test_a_broken_record_blocks_the_survey_until_the_trial_is_rerun(rig: Rig) -> None:
    study = rig.study
    sid = enrol_and_start(study)
    jump(study, sid, TRIAL)
    pairing = study.pair_tablet(sid, "http://panel.test")

    runs = [to_survey(rig, sid)]
    while not study.view(sid)["record_check"]["whole"] and len(runs) < 4:  # the machine's own
        study.act(sid, "rerun", reason=REASON)
        runs.append(to_survey(rig, sid))
    view = study.view(sid)
    assert view["record_check"]["whole"] is True, view["record_check"]
    assert "rerun" not in view["actions"]
    assert study.tablet_screen(sid, pairing.token)["state"] == "question"
    with pytest.raises(ConflictError, match="nothing to re-run"):
        study.act(sid, "rerun", reason=REASON)
    trial_id = runs[-1]
    with study.store.engine.connect() as conn:
        end = conn.scalar(
            select(Event.detail).where(Event.trial_id == trial_id, Event.kind == "trial_end")
        )
    # What the loop reported at the trial's end, which the check holds the record to.
    assert end["samples"] > 400 and end["missed_ticks"] >= 0 and end["clock_speed"] == SPEED

    # Each damage alone closes the survey with its reason (then it is undone).
    s = SampleRow
    engine = study.store.engine
    with engine.begin() as conn:  # closed without its metrics
        n = conn.scalar(select(Trial.samples_count).where(Trial.id == trial_id))
        conn.execute(update(Trial).where(Trial.id == trial_id).values(samples_count=None))
    blocked(study, sid, pairing.token, trial_id, "its metrics were not computed")
    with engine.begin() as conn:
        conn.execute(update(Trial).where(Trial.id == trial_id).values(samples_count=n))
    assert study.view(sid)["record_check"]["whole"] is True

    shift = 3.0  # 3 s of loop time (1.5 s of the wall) without a sample after tick 200
    with engine.begin() as conn:
        conn.execute(update(s).where(s.trial_id == trial_id, s.tick >= 200).values(t=s.t + shift))
    blocked(study, sid, pairing.token, trial_id, "gap of 30")
    with engine.begin() as conn:
        conn.execute(update(s).where(s.trial_id == trial_id, s.tick >= 200).values(t=s.t - shift))
    assert study.view(sid)["record_check"]["whole"] is True

    with engine.begin() as conn:  # the last 300 samples never committed
        conn.execute(delete(s).where(s.trial_id == trial_id, s.tick >= n - 300))
        assert conn.scalar(select(func.count()).where(s.trial_id == trial_id, s.tick >= 0)) == (
            n - 300
        )
    words = f"only {n - 300} of the {n} samples the loop recorded are committed"
    blocked(study, sid, pairing.token, trial_id, words)

    # The re-run: with a reason, back to the trial's step as its next attempt.
    with pytest.raises(ConflictError, match="needs a reason"):
        study.act(sid, "rerun")
    view = study.act(sid, "rerun", reason=REASON)
    assert (view["step"]["id"], view["stage"], view["attempt"]) == (TRIAL, "ready", len(runs) + 1)
    assert view["record_check"] is None
    deviations = [e["detail"] for e in events(study, sid, "deviation")]
    assert {d["deviation"] for d in deviations} >= {"rerun", "record_not_whole"}
    assert any(words in (d.get("problem") or "") for d in deviations)

    # A whole record opens the survey; the answers are about the accepted re-run.
    runs.append(to_survey(rig, sid))
    while not study.view(sid)["record_check"]["whole"] and len(runs) < 6:
        study.act(sid, "rerun", reason=REASON)
        runs.append(to_survey(rig, sid))
    first = submit_screen(study, sid, pairing.token)
    second = submit_screen(study, sid, pairing.token)
    assert (first["number"], second["number"]) == (1, 2)
    assert {a["trial_id"] for a in study.store.answers(sid, SURVEY)} == {runs[-1]}
    trials = [(t["id"], t["step"], t["attempt"]) for t in study.view(sid)["trials"]]
    assert trials == [(run, TRIAL, attempt) for attempt, run in enumerate(runs, start=1)]
