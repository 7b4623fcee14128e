"""Simulated cohorts through the real study service, twin and database (SQLite and PostgreSQL).

Trials run at the twin's 100 Hz control rate to keep the tests short; a
session is otherwise exactly the protocol a person goes through.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from backend.analysis.run import analyze_store
from backend.simulation.cohort import CohortError, participant_code, run_cohort
from backend.storage.db import make_engine
from backend.storage.models import (
    SAMPLE_COLUMNS,
    Participant,
    SampleRow,
    StudySession,
    SurveyResponse,
    Trial,
)
from backend.storage.store import DatabaseTrialStore
from backend.study.plan import draw_plan
from backend.study.store import StudyStore

RATE_HZ = 100.0
#: Answer rows of one session: demographics (3 items), then per round 1 + 4.
ANSWERS_PER_SESSION = 3 + 5 * (1 + 4)


def _answers(url: str) -> dict[tuple[str, str, str], str]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                select(
                    Participant.code, SurveyResponse.step, SurveyResponse.item, SurveyResponse.raw
                )
                .join(StudySession, StudySession.id == SurveyResponse.session_id)
                .join(Participant, Participant.id == StudySession.participant_id)
            ).all()
    finally:
        engine.dispose()
    return {(code, step, item): raw for code, step, item, raw in rows}


def _samples_by_step(url: str) -> dict[tuple[str, str | None, int], list[tuple[Any, ...]]]:
    """Every trial's samples, keyed by (participant code, step, attempt at that step from 0).

    Trial ids differ from run to run (two workers take turns); these keys do not. Flags
    are compared as 0/1 (SQLite stores integers, PostgreSQL booleans), floats exactly.
    """
    columns = [getattr(SampleRow, c) for c in SAMPLE_COLUMNS if c != "trial_id"]
    engine = make_engine(url)
    out: dict[tuple[str, str | None, int], list[tuple[Any, ...]]] = {}
    try:
        with engine.connect() as conn:
            trials = conn.execute(
                select(Trial.id, Participant.code, Trial.step)
                .join(StudySession, StudySession.id == Trial.session_id)
                .join(Participant, Participant.id == StudySession.participant_id)
                .order_by(Trial.id)
            ).all()
            attempts: dict[tuple[str, str | None], int] = {}
            for trial_id, code, step in trials:
                n = attempts[code, step] = attempts.get((code, step), -1) + 1
                rows = conn.execute(
                    select(*columns).where(SampleRow.trial_id == trial_id).order_by(SampleRow.tick)
                ).all()
                out[code, step, n] = [
                    tuple(int(v) if isinstance(v, bool) else v for v in row) for row in rows
                ]
    finally:
        engine.dispose()
    return out


def _check_sessions_complete(url: str, participants: int) -> None:
    """Every session completed, every trial step with one accepted trial, every screen answered."""
    engine = make_engine(url)
    store = StudyStore(engine)
    try:
        sessions = store.sessions()
        assert sorted(s.participant_code for s in sessions) == [
            participant_code(i) for i in range(participants)
        ]
        for s in sessions:
            assert s.status == "completed" and s.state.completed
            trial_steps = [step.id for step in s.plan.steps if step.kind == "trial"]
            for step_id in trial_steps:
                assert store.accepted_trial(s.id, step_id) is not None, (s.id, step_id)
            assert len(store.answers(s.id)) == ANSWERS_PER_SESSION
        with engine.connect() as conn:
            running = conn.scalar(select(func.count()).where(Trial.status == "running"))
        assert running == 0
    finally:
        engine.dispose()


def _analysis(url: str, out: Path) -> dict[str, Any]:
    store = DatabaseTrialStore.open(url, writer=False)
    try:
        return analyze_store(store, out)
    finally:
        store.close()


def test_three_participants_on_sqlite_and_postgresql_give_the_same_answers(
    tmp_path: Path, pg_url: str
) -> None:
    sqlite_url = f"sqlite:///{tmp_path}/soalab.db"
    results = {}
    for name, url in (("sqlite", sqlite_url), ("postgresql", pg_url)):
        results[name] = run_cohort(url, 3, seed=11, workers=2, control_rate_hz=RATE_HZ)
        r = results[name]
        assert r.completed and r.participants == 3 and r.workers == 2
        assert r.trials >= 3 * 31 and r.simulated_s > 0
        _check_sessions_complete(url, 3)
    # The same seed and N: the same plans and the same answers, whatever the database and
    # whichever worker ran whom.
    answers = _answers(sqlite_url)
    assert len(answers) == 3 * ANSWERS_PER_SESSION
    assert _answers(pg_url) == answers
    # ... and the same trials, sample for sample: the idle loop between trials ticks only
    # for the study's requests, so wall time (the database's, the other worker's) is not in
    # the data.
    samples = _samples_by_step(sqlite_url)
    assert len(samples) >= 3 * 31 and all(samples.values())
    pg_samples = _samples_by_step(pg_url)
    assert pg_samples.keys() == samples.keys()
    differing = [key for key in samples if pg_samples[key] != samples[key]]
    assert not differing, f"{len(differing)} of {len(samples)} trials differ, e.g. {differing[:3]}"
    # The export passes the analysis: every planned test has its data.
    report = _analysis(sqlite_url, tmp_path / "report")
    assert [row["n"] for row in report["rq1"]["by_delta"]] == [3] * 5
    for item in ("obey", "control", "intended", "movement"):
        assert report["rq2"]["items"][item]["kruskal"]["N"] == 15
    assert report["rq3"]["n"] == 15 and report["rq3"]["pearson_r"] is not None
    assert report["rq5"]["trials"] == 3 * 8 and report["rq6"]["trials"] == 3 * 8


def test_a_database_holding_a_cohort_needs_resume(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/soalab.db"
    store = DatabaseTrialStore.open(url)
    try:
        from backend.study.service import StudyService  # noqa: PLC0415

        StudyService(StudyStore(store.engine), None).enrol(participant_code(0), 1)
    finally:
        store.close()
    with pytest.raises(CohortError, match="--resume"):
        run_cohort(url, 1, seed=0, workers=1, control_rate_hz=RATE_HZ)
    with pytest.raises(CohortError, match="another cohort"):
        run_cohort(url, 1, seed=0, workers=1, control_rate_hz=RATE_HZ, resume=True)


def _count(url: str, status: str) -> int:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return int(conn.scalar(select(func.count()).where(Trial.status == status)) or 0)
    finally:
        engine.dispose()


def test_a_killed_run_resumes_at_the_step_in_flight(tmp_path: Path) -> None:
    data = tmp_path / "study"
    url = f"sqlite:///{(data / 'soalab.db').resolve()}"
    cmd = [
        sys.executable,
        "-m",
        "backend.cli",
        "simulate",
        "cohort",
        "--participants",
        "1",
        "--workers",
        "1",
        "--seed",
        "3",
        "--control-rate-hz",
        str(RATE_HZ),
        "--data-dir",
        str(data),
    ]
    proc = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            try:
                if _count(url, "ok") >= 3 and _count(url, "running"):
                    break
            except OperationalError:  # not created or not migrated yet
                pass
            assert proc.poll() is None, "the cohort ended before it could be killed"
            time.sleep(0.2)
        else:
            pytest.fail("no trial was running in time")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the command and its worker, mid-trial
        proc.wait(30)
    assert _count(url, "running") == 1
    ok_before = _count(url, "ok")

    result = run_cohort(url, 1, seed=3, workers=1, control_rate_hz=RATE_HZ, resume=True)

    assert result.completed and result.participants == 1
    assert _count(url, "interrupted") == 1  # the cut trial, kept as it was cut
    assert _count(url, "ok") >= 31 >= ok_before
    _check_sessions_complete(url, 1)
    engine = make_engine(url)
    try:
        events = StudyStore(engine).events(1, limit=10_000, kind="deviation")
    finally:
        engine.dispose()
    assert [e["detail"]["deviation"] for e in events] == ["rerun"]
    # The resumed participant still has their own plan and answers.
    answers = _answers(url)
    assert len(answers) == ANSWERS_PER_SESSION
    plan = draw_plan(_participant_seed(url))
    assert {step for (_, step, _) in answers} == {s.id for s in plan.steps if s.kind == "survey"}


def _participant_seed(url: str) -> int:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return int(conn.scalar(select(Participant.seed)) or 0)
    finally:
        engine.dispose()
