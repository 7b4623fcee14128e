"""The study store's session reads: one query each, the parsed plan never stale."""

from __future__ import annotations

import dataclasses

from sqlalchemy import update

from backend.storage.db import make_engine, upgrade
from backend.storage.models import Participant, StudySession
from backend.study import runner
from backend.study.plan import draw_plan
from backend.study.store import StudyStore


def open_store(db_url: str) -> StudyStore:
    engine = make_engine(db_url)
    upgrade(engine)
    return StudyStore(engine)


def test_a_rewritten_plan_is_read_back_not_the_one_parsed_before(db_url: str):
    store = open_store(db_url)
    try:
        first, other = draw_plan(11), draw_plan(12)
        assert first != other
        pid = store.add_participant("P01", first, "")["id"]
        sid = store.add_session(pid, runner.initial_state(first), [])
        row = store.session(sid)
        assert row is not None and row.plan == first
        with store.engine.begin() as conn:
            conn.execute(
                update(Participant).where(Participant.id == pid).values(plan=other.to_json_dict())
            )
        for read in (store.session(sid), store.sessions()[0], store.sessions("active")[0]):
            assert read is not None and read.plan == other
    finally:
        store.engine.dispose()


def test_sessions_and_running_sessions_read_what_is_stored(db_url: str):
    store = open_store(db_url)
    try:
        ids = []
        for i in range(3):
            plan = draw_plan(20 + i)
            pid = store.add_participant(f"P{i}", plan, "")["id"]
            ids.append(store.add_session(pid, runner.initial_state(plan), []))
        assert [r.id for r in store.sessions()] == ids
        assert [store.session(i) for i in ids] == store.sessions()
        row = store.session(ids[1])
        assert row is not None
        running = dataclasses.replace(row.state, stage="running", trial_id=None)
        store.save_transition(ids[1], row.revision, running, [])
        assert store.running_sessions(7) == []
        with store.engine.begin() as conn:
            conn.execute(update(StudySession).where(StudySession.id == ids[1]).values(trial_id=7))
        assert [r.id for r in store.running_sessions(7)] == [ids[1]]
        assert store.running_sessions(8) == []
        with store.engine.begin() as conn:
            conn.execute(
                update(StudySession).where(StudySession.id == ids[1]).values(status="completed")
            )
        assert store.running_sessions(7) == []
        assert [r.id for r in store.sessions("active")] == [ids[0], ids[2]]
    finally:
        store.engine.dispose()
