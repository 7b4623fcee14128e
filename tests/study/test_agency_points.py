"""RQ4 live: each rated trial's agency proxy against its SoA answers, blinded as the trials."""

from __future__ import annotations

import math

import pytest
from sqlalchemy import update

from backend.storage.db import make_engine, upgrade
from backend.storage.models import Trial
from backend.study.service import StudyService
from backend.study.store import StudyStore
from tests.storage.test_record_check import record, ticks

from .test_study_service import SEED, enrol_and_start, jump, submit_screen

TRIAL = "perception/round-1/trial-2"
SURVEY = "perception/round-1/survey"


@pytest.fixture
def study(db_url: str):
    engine = make_engine(db_url)
    upgrade(engine)
    try:
        yield StudyService(StudyStore(engine), None)
    finally:
        engine.dispose()


def test_a_rated_trial_is_a_point_once_unblinded(study: StudyService) -> None:
    sid = enrol_and_start(study, seed=SEED)
    engine = study.store.engine
    trial_id = record(engine, ticks(1000))  # a whole record, made a confirmed trial of the step
    with engine.begin() as conn:
        conn.execute(
            update(Trial)
            .where(Trial.id == trial_id)
            .values(
                session_id=sid,
                phase="perception",
                step=TRIAL,
                attempt=1,
                success_confirmed=True,
                theta_d_mean_rad=math.radians(20.0),
            )
        )
    jump(study, sid, SURVEY)
    assert study.view(sid)["agency"] == {"points": [], "hidden": 0}
    token = study.pair_tablet(sid, "http://panel.test").token
    submit_screen(study, sid, token)  # perception
    submit_screen(study, sid, token)  # soa: every item's first option
    # Blind (a perception-test trial): counted, not shown; its proxy would reveal alpha.
    assert study.view(sid)["agency"] == {"points": [], "hidden": 1}
    study.act(sid, "unblind", reason="checking the monitor")
    [point] = study.view(sid)["agency"]["points"]
    scores = [a["score"] for a in study.store.answers(sid, SURVEY) if a["instrument"] == "soa"]
    assert point == {
        "trial_id": trial_id,
        "theta_d_mean_rad": pytest.approx(math.radians(20.0)),
        "soa_mean": pytest.approx(sum(scores) / len(scores)),
    }
    assert study.view(sid)["agency"]["hidden"] == 0
