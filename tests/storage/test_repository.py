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

# Six ticks 0.6 s apart: TCP path 0.5 + 1.2 + 0 + 1.3 + 0 (NaN step skipped) = 3.0 m.
P = [(0, 0, 0), (0.3, 0.4, 0), (0.3, 0.4, 1.2), (0.3, 0.4, 1.2), (0, 0, 0), (math.nan, 0, 0)]
ALPHA = [0.5, 0.5, 0.7, 0.7, 0.2, 0.2]  # 2 changes, 1.2 s apart
THETA = [math.nan, 0.1, math.nan, 0.3, 0.5, math.nan]  # mean 0.3
DT_S = 0.6


def _record(engine, trial_id, ps=P, alphas=ALPHA, thetas=THETA, dt_s=DT_S, phases=None):
    phases = phases or ["idle"] * len(ps)
    with SampleWriter(engine) as writer:
        rec = writer.recorder_for(trial_id)
        for i, (p, a, th, ph) in enumerate(zip(ps, alphas, thetas, phases, strict=True)):
            rec.append(
                make_sample(
                    i,
                    t=i * dt_s,
                    p_tcp=np.array(p, dtype=float),
                    alpha=a,
                    theta_d=th,
                    grasp_phase=ph,
                )
            )


@pytest.mark.parametrize("chunk_rows", [2, 20_000])
def test_finish_trial_computes_the_metrics_of_a_hand_made_sequence(engine, chunk_rows):
    repo = Repository(engine, chunk_rows=chunk_rows)
    trial_id = new_trial(engine)
    _record(engine, trial_id)
    trial = repo.finish_trial(trial_id, "ok", True)
    assert trial.status == "ok" and trial.grasp_success is True
    assert trial.samples_count == 6
    assert trial.duration_s == pytest.approx(5 * DT_S, abs=1e-15)
    assert trial.path_length_m == pytest.approx(3.0, abs=1e-12)
    assert trial.path_length_to_grasp_m == trial.path_length_m  # no grasp started
    assert trial.alpha_changes == 2
    a = np.array(ALPHA)
    assert trial.alpha_mean == pytest.approx(a.mean(), abs=1e-15)
    assert trial.alpha_std == pytest.approx(a.std(), abs=1e-15)  # population std
    assert (trial.alpha_start, trial.alpha_min, trial.alpha_max, trial.alpha_final) == (
        0.5,
        0.2,
        0.7,
        0.2,
    )
    assert trial.alpha_perceptible_change is True
    assert trial.theta_d_mean_rad == pytest.approx(0.3, abs=1e-15)
    assert trial.ended_at is not None and trial.ended_at >= trial.started_at
    assert trial.ended_at.tzinfo is not None


@pytest.mark.parametrize("chunk_rows", [1, 3, 20_000])
def test_alpha_changes_counts_runs_of_changed_samples_with_short_pauses_as_one(engine, chunk_rows):
    # Ticks 2 ms apart: six presses in a row (one change), a pause of 0.5 s (still the
    # same change), then 0.502 s later another (a second change), then one more alone.
    times = [0.0, 0.002, 0.004, 0.006, 0.008, 0.010, 0.012, 0.512, 1.014, 1.016, 3.0]
    alphas = [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.9, 0.4]
    n = len(times)
    trial_id = new_trial(engine)
    with SampleWriter(engine) as writer:
        rec = writer.recorder_for(trial_id)
        for i, (t, a) in enumerate(zip(times, alphas, strict=True)):
            rec.append(make_sample(i, t=t, alpha=a, p_tcp=np.array([0.0, 0.0, i * 0.01])))
    trial = Repository(engine, chunk_rows=chunk_rows).finish_trial(trial_id, "aborted")
    assert trial.alpha_changes == 3
    assert trial.path_length_m == pytest.approx((n - 1) * 0.01, abs=1e-15)
    assert (trial.alpha_start, trial.alpha_min, trial.alpha_max, trial.alpha_final) == (
        0.5,
        0.4,
        0.9,
        0.4,
    )
    assert trial.grasp_success is None


@pytest.mark.parametrize("value", [0.1, 0.3, 0.7, 1.0 / 3.0])
def test_a_constant_alpha_has_std_exactly_zero_and_mean_exactly_the_constant(engine, value):
    n = 1000  # numpy's mean of 1000 copies of 0.1 is 0.10000000000000007
    trial_id = new_trial(engine)
    _record(
        engine,
        trial_id,
        ps=[(0, 0, 0)] * n,
        alphas=[value] * n,
        thetas=[0.1] * n,
        dt_s=0.002,
    )
    trial = Repository(engine, chunk_rows=300).finish_trial(trial_id, "ok")
    assert trial.alpha_std == 0.0
    assert trial.alpha_mean == value
    assert trial.alpha_changes == 0
    assert trial.alpha_perceptible_change is False


@pytest.mark.parametrize(
    ("alphas", "perceptible"),
    [([0.5, 0.7], True), ([0.5, 0.69], False), ([0.3, 0.5, 0.3], True), ([0.0, 0.1], False)],
)
def test_a_perceptible_change_is_a_range_of_at_least_point_two(engine, alphas, perceptible):
    n = len(alphas)
    trial_id = new_trial(engine)
    _record(engine, trial_id, ps=[(0, 0, 0)] * n, alphas=alphas, thetas=[0.1] * n)
    assert Repository(engine).finish_trial(trial_id, "ok").alpha_perceptible_change is perceptible


@pytest.mark.parametrize("chunk_rows", [2, 20_000])
def test_path_length_to_grasp_stops_where_the_grasp_action_starts(engine, chunk_rows):
    # 1 m + 1 m by the participant, then the grasp's approach (0.05 m) and lift (0.05 m).
    ps = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (1.05, 1, 0), (1.05, 1, 0.05), (1.05, 1, 0.05)]
    phases = ["idle", "idle", "idle", "approach", "lift", "succeeded"]
    n = len(ps)
    trial_id = new_trial(engine)
    _record(engine, trial_id, ps=ps, alphas=[0.5] * n, thetas=[0.1] * n, phases=phases)
    trial = Repository(engine, chunk_rows=chunk_rows).finish_trial(trial_id, "ok", True)
    assert trial.path_length_m == pytest.approx(2.1, abs=1e-12)
    assert trial.path_length_to_grasp_m == pytest.approx(2.0, abs=1e-12)


def test_a_trial_without_samples_gets_empty_metrics(engine):
    repo = Repository(engine)
    trial = repo.finish_trial(new_trial(engine), "aborted", None)
    assert trial.samples_count == 0 and trial.alpha_changes == 0
    assert trial.duration_s is None and trial.path_length_m is None
    assert trial.alpha_mean is None and trial.alpha_std is None
    assert trial.alpha_start is None and trial.alpha_perceptible_change is None
    assert trial.path_length_to_grasp_m is None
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
