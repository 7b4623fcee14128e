"""Assistance options through the control service: what ran is recorded with the trial.

Rehearsal trials (the scripted participant) on the twin and a real database
(a SQLite file and a PostgreSQL schema).
"""

from __future__ import annotations

import math

import pytest
from sqlalchemy import select

from backend.control.assistance import Assistance, AssistanceError
from backend.control.loop import RealTimeClock
from backend.control.service import ServiceError, TrialSpec
from backend.storage.models import SampleRow, Trial
from tests.control.test_service import max_rehearsal_speed, open_service, store_of
from tests.storage.conftest import db_url, pg_schema, pg_url

__all__ = ["db_url", "open_service", "pg_schema", "pg_url"]

CAP = Assistance(alpha_cap="agency_cap", theta_max_rad=math.radians(25))
INFER = Assistance(goal_source="inferred", goal_candidates=("cylinder/near", "golf_ball/near"))


def _trial_and_samples(service, trial_id):
    store = store_of(service)
    assert store.flush()
    with store.engine.connect() as conn:
        trial = conn.execute(select(Trial).where(Trial.id == trial_id)).one()
        samples = conn.execute(
            select(SampleRow.__table__)
            .where(SampleRow.trial_id == trial_id, SampleRow.before_start.is_(False))
            .order_by(SampleRow.tick)
        ).all()
    return trial, samples


def test_an_agency_cap_trial_records_its_cap_and_every_ticks_alpha_used(open_service):
    service, ends = open_service(
        clock=RealTimeClock(speed=max_rehearsal_speed(), spin_s=0.0), rehearsal=True
    )
    trial_id = service.start_trial(TrialSpec("cylinder", "far", "fixed", 0.9, assistance=CAP))
    assert ends.wait(trial_id)[0] == "ok"
    trial, samples = _trial_and_samples(service, trial_id)
    assert (trial.alpha_cap, trial.theta_max_rad) == (
        "agency_cap",
        pytest.approx(CAP.theta_max_rad),
    )
    assert (trial.goal_source, trial.goal_candidates, trial.goal_threshold) == ("known", None, None)
    assert samples
    assert all(s.alpha == 0.9 and s.alpha_used <= 0.9 for s in samples)
    assert any(s.alpha_capped for s in samples)
    assert all(s.alpha_capped == (s.alpha_used < s.alpha) for s in samples)
    theta = [s.theta_d for s in samples if s.theta_d is not None and not s.workspace_limited]
    assert max(theta) <= CAP.theta_max_rad + 1e-7


def test_a_goal_inference_trial_records_its_candidates_and_the_posterior(open_service):
    service, ends = open_service(
        clock=RealTimeClock(speed=max_rehearsal_speed(), spin_s=0.0), rehearsal=True
    )
    trial_id = service.start_trial(TrialSpec("golf_ball", "near", "fixed", 0.5, assistance=INFER))
    assert ends.wait(trial_id)[0] == "ok"
    trial, samples = _trial_and_samples(service, trial_id)
    assert (trial.alpha_cap, trial.theta_max_rad) == ("none", None)
    assert trial.goal_source == "inferred"
    assert trial.goal_candidates == "cylinder/near golf_ball/near"
    assert trial.goal_threshold == pytest.approx(0.8)
    assert all(s.goal_posterior_3 is None for s in samples)
    assert all(
        math.isclose(s.goal_posterior_1 + s.goal_posterior_2, 1.0, abs_tol=1e-9) for s in samples
    )
    inferred = [s.goal_inferred for s in samples if s.goal_inferred is not None]
    assert inferred and inferred[-1] == 2  # the golf ball, the second candidate (1-based)


def test_a_paper_trial_records_no_cap_and_a_known_goal(open_service):
    service, ends = open_service(
        clock=RealTimeClock(speed=max_rehearsal_speed(), spin_s=0.0), rehearsal=True
    )
    trial_id = service.start_trial(TrialSpec("cylinder", "near", "fixed", 0.5))
    assert ends.wait(trial_id)[0] == "ok"
    trial, samples = _trial_and_samples(service, trial_id)
    assert (trial.alpha_cap, trial.goal_source) == ("none", "known")
    assert all(s.alpha_used == s.alpha and not s.alpha_capped for s in samples)
    assert all(s.goal_posterior_1 is None and s.goal_inferred is None for s in samples)


def test_bad_assistance_settings_are_refused_before_anything_runs():
    with pytest.raises(AssistanceError, match="theta_max_rad"):
        Assistance(alpha_cap="agency_cap")
    with pytest.raises(AssistanceError, match="theta_max_rad"):
        Assistance(alpha_cap="agency_cap", theta_max_rad=4.0)
    with pytest.raises(AssistanceError, match="set alpha_cap"):
        Assistance(theta_max_rad=0.3)
    with pytest.raises(AssistanceError, match="2 to 3"):
        Assistance(goal_source="inferred", goal_candidates=("cylinder/near",))
    with pytest.raises(AssistanceError, match="unknown candidate"):
        Assistance(goal_source="inferred", goal_candidates=("cylinder/near", "mug/left"))
    with pytest.raises(AssistanceError, match="different object"):
        Assistance(goal_source="inferred", goal_candidates=("cylinder/near", "cylinder/far"))
    with pytest.raises(ServiceError, match="not among the candidates"):
        TrialSpec("cylinder", "far", assistance=INFER)
