"""Repository: trial life cycle, metrics on a hand-made sequence, crash recovery, events."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from sqlalchemy.exc import IntegrityError

from backend.storage.repository import Repository, TrialNotFoundError
from backend.storage.writer import SampleWriter
from tests.storage._helpers import make_sample, new_trial

# Six ticks: TCP path 0.5 + 1.2 + 0 + 1.3 + 0 (NaN step skipped) = 3.0 m.
P = [(0, 0, 0), (0.3, 0.4, 0), (0.3, 0.4, 1.2), (0.3, 0.4, 1.2), (0, 0, 0), (math.nan, 0, 0)]
ALPHA = [0.5, 0.5, 0.7, 0.7, 0.2, 0.2]  # 2 changes
THETA = [math.nan, 0.1, math.nan, 0.3, 0.5, math.nan]  # mean 0.3


def _record(engine, trial_id, ps=P, alphas=ALPHA, thetas=THETA):
    with SampleWriter(engine) as writer:
        rec = writer.recorder_for(trial_id)
        for i, (p, a, th) in enumerate(zip(ps, alphas, thetas, strict=True)):
            rec.append(make_sample(i, p_tcp=np.array(p, dtype=float), alpha=a, theta_d=th))


@pytest.mark.parametrize("chunk_rows", [2, 20_000])
def test_finish_trial_computes_the_metrics_of_a_hand_made_sequence(engine, chunk_rows):
    repo = Repository(engine, chunk_rows=chunk_rows)
    trial_id = new_trial(engine)
    _record(engine, trial_id)
    trial = repo.finish_trial(trial_id, "ok", True)
    assert trial.status == "ok" and trial.grasp_success is True
    assert trial.samples_count == 6
    assert trial.duration_s == pytest.approx(5 * 0.002, abs=1e-15)
    assert trial.path_length_m == pytest.approx(3.0, abs=1e-12)
    assert trial.alpha_changes == 2
    a = np.array(ALPHA)
    assert trial.alpha_mean == pytest.approx(a.mean(), abs=1e-15)
    assert trial.alpha_std == pytest.approx(a.std(), abs=1e-15)  # population std
    assert trial.theta_d_mean_rad == pytest.approx(0.3, abs=1e-15)
    assert trial.ended_at is not None and trial.ended_at >= trial.started_at
    assert trial.ended_at.tzinfo is not None


def test_alpha_changes_counts_every_tick_that_differs_from_the_previous_one(engine):
    trial_id = new_trial(engine)
    alphas = [0.1, 0.2, 0.2, 0.1, 0.1, 0.1, 0.9]
    n = len(alphas)
    _record(engine, trial_id, [(0, 0, i * 0.01) for i in range(n)], alphas, [0.2] * n)
    trial = Repository(engine, chunk_rows=3).finish_trial(trial_id, "aborted")
    assert trial.alpha_changes == 3
    assert trial.path_length_m == pytest.approx(0.06, abs=1e-15)
    assert trial.grasp_success is None


def test_a_trial_without_samples_gets_empty_metrics(engine):
    repo = Repository(engine)
    trial = repo.finish_trial(new_trial(engine), "aborted", None)
    assert trial.samples_count == 0 and trial.alpha_changes == 0
    assert trial.duration_s is None and trial.path_length_m is None
    assert trial.alpha_mean is None and trial.alpha_std is None
    assert trial.theta_d_mean_rad is None


def test_theta_mean_is_null_when_the_angle_is_never_defined(engine):
    trial_id = new_trial(engine)
    _record(engine, trial_id, thetas=[math.nan] * len(P))
    assert Repository(engine).finish_trial(trial_id, "ok").theta_d_mean_rad is None


def test_mark_running_as_interrupted_after_a_crash(engine):
    repo = Repository(engine)
    crashed = new_trial(engine)
    _record(engine, crashed)
    never_recorded = new_trial(engine)
    done = new_trial(engine)
    repo.finish_trial(done, "ok", False)
    assert repo.mark_running_as_interrupted() == [crashed, never_recorded]
    a = repo.get_trial(crashed)
    assert a is not None
    assert (a.status, a.samples_count, a.alpha_changes, a.ended_at) == ("interrupted", 6, 2, None)
    assert a.path_length_m == pytest.approx(3.0, abs=1e-12)
    b = repo.get_trial(never_recorded)
    assert b is not None and (b.status, b.samples_count) == ("interrupted", 0)
    c = repo.get_trial(done)
    assert c is not None and (c.status, c.grasp_success) == ("ok", False)
    assert repo.mark_running_as_interrupted() == []


def test_create_get_list_and_validation(engine):
    repo = Repository(engine)
    started = dt.datetime(2026, 5, 9, 9, 30, 0, 123456, tzinfo=dt.timezone(dt.timedelta(hours=2)))
    ids = [
        repo.create_trial(
            task="cylinder",
            goal="near",
            alpha_mode="fixed",
            alpha_initial=0.25,
            control_rate_hz=500.0,
            robot="twin",
            settings={"v_max": 0.1, "nested": {"x": [1, 2]}},
            study={"phase": "training", "step": "3", "round": 2, "attempt": 1},
            started_at=started,
        )
        for _ in range(3)
    ]
    assert ids == sorted(ids) and len(set(ids)) == 3
    t = repo.get_trial(ids[0])
    assert t is not None
    assert t.started_at == started and t.started_at.utcoffset() == dt.timedelta(0)
    assert (t.task, t.goal, t.alpha_mode, t.alpha_initial, t.status) == (
        "cylinder",
        "near",
        "fixed",
        0.25,
        "running",
    )
    assert t.settings == {"v_max": 0.1, "nested": {"x": [1, 2]}}
    assert (t.session_id, t.phase, t.step, t.round, t.attempt) == (None, "training", "3", 2, 1)
    with pytest.raises(ValueError, match="unknown study fields"):
        repo.create_trial(
            task="cylinder",
            goal="near",
            alpha_mode="fixed",
            alpha_initial=0.25,
            control_rate_hz=500.0,
            robot="twin",
            study={"participant": "P1"},
        )
    assert [x.id for x in repo.list_trials(2)] == [ids[2], ids[1]]
    assert repo.get_trial(10_000) is None
    with pytest.raises(TrialNotFoundError):
        repo.finish_trial(10_000, "ok")
    with pytest.raises(ValueError, match="alpha_mode"):
        repo.create_trial(
            task="x",
            goal="y",
            alpha_mode="auto",
            alpha_initial=0.5,
            control_rate_hz=500,
            robot="twin",
        )
    with pytest.raises(ValueError, match="status"):
        repo.finish_trial(ids[0], "running")
    with pytest.raises(ValueError, match="naive"):
        repo.create_trial(
            task="x",
            goal="y",
            alpha_mode="dial",
            alpha_initial=0.5,
            control_rate_hz=500,
            robot="twin",
            started_at=dt.datetime(2026, 1, 1),
        )


def test_the_database_refuses_an_unknown_status(engine):
    trial_id = new_trial(engine)
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.exec_driver_sql(f"UPDATE trials SET status = 'weird' WHERE id = {trial_id}")


def test_events_direct(engine):
    repo = Repository(engine)
    trial_id = new_trial(engine)
    at = dt.datetime(2026, 5, 9, 10, 0, tzinfo=dt.UTC)
    first = repo.add_event("estop", {"engaged": True}, at=at)
    second = repo.add_event("button", {"pressed": True}, trial_id=trial_id, t=1.5)
    assert second > first
    events = repo.list_events()
    assert [(e.kind, e.trial_id, e.t, e.detail) for e in events] == [
        ("estop", None, None, {"engaged": True}),
        ("button", trial_id, 1.5, {"pressed": True}),
    ]
    assert events[0].at == at
    assert [e.id for e in repo.list_events(trial_id)] == [second]
