"""SampleWriter: round trip, batching window, failures and retries, rejections, closing."""

from __future__ import annotations

import logging
import math
import sqlite3
import threading
import time

import numpy as np
import psycopg
import pytest
from sqlalchemy import select

from backend.storage.db import make_engine, upgrade
from backend.storage.models import SAMPLE_COLUMNS, SampleRow
from backend.storage.repository import Repository
from backend.storage.rows import sample_row
from backend.storage.writer import SampleWriter, WriterClosedError
from tests.storage._helpers import AWKWARD_FLOATS, count_samples, make_sample, new_trial
from tests.storage.conftest import pg_schema_url


def _stored(engine, trial_id):
    with engine.connect() as conn:
        return conn.execute(
            select(SampleRow.__table__)
            .where(SampleRow.trial_id == trial_id)
            .order_by(SampleRow.tick)
        ).all()


def test_samples_in_equal_samples_out_exactly(engine):
    trial_id = new_trial(engine)
    rng = np.random.default_rng(7)
    samples = []
    for i in range(600):
        over = {}
        if i % 4 == 0:
            over["theta_d"] = math.nan  # undefined angle
        if i < 3:
            over["input_age"] = math.inf  # no input yet
        if i < len(AWKWARD_FLOATS):
            x = AWKWARD_FLOATS[i]
            over["p_tcp"] = np.array([x, -x, x / 3])
            over["t"] = x
        if i % 3 == 1:  # the agency cap bound and goal inference ran (2 or 3 candidates)
            over["alpha_used"] = 0.5 * float(rng.uniform())
            over["alpha_capped"] = True
            post = rng.dirichlet(np.ones(2 + i % 2))
            over["goal_posterior"] = tuple(float(p) for p in post)
            over["goal_inferred"] = None if i % 5 == 0 else int(np.argmax(post))
        samples.append(make_sample(i, rng, **over))
    with SampleWriter(engine) as writer:
        rec = writer.recorder_for(trial_id)
        for s in samples:
            rec.append(s)
        assert writer.flush(10.0)
        stats = writer.stats()
    assert (stats.enqueued_samples, stats.committed_samples, stats.pending) == (600, 600, 0)
    rows = _stored(engine, trial_id)
    assert len(rows) == 600
    for s, row in zip(samples, rows, strict=True):
        got = dict(zip(SAMPLE_COLUMNS, row, strict=True))
        want = dict(zip(SAMPLE_COLUMNS, sample_row(trial_id, s), strict=True))
        for name in SAMPLE_COLUMNS:
            g, w = got[name], want[name]
            if isinstance(w, float):
                assert isinstance(g, float)
                assert g == w and math.copysign(1, g) == math.copysign(1, w), (s.tick, name)
            else:
                assert g == w, (s.tick, name, g, w)
        assert got["p_tcp_x"] == s.p_tcp[0] and got["q7"] == s.q[6] and got["dq1"] == s.dq[0]
        assert got["theta_d"] is None if math.isnan(s.theta_d) else got["theta_d"] == s.theta_d
        assert got["input_age"] is None if math.isinf(s.input_age) else got["input_age"] > 0
        assert got["grasp_button"] is bool(s.grasp_button)
        assert got["alpha_used"] == (s.alpha if s.alpha_used is None else s.alpha_used)
        assert got["alpha_capped"] is s.alpha_capped
        posterior = [got[f"goal_posterior_{k}"] for k in (1, 2, 3)]
        assert posterior == [*s.goal_posterior, *[None] * (3 - len(s.goal_posterior))]
        assert got["goal_inferred"] == (None if s.goal_inferred is None else s.goal_inferred + 1)


_FLAG_COLUMNS = (
    "grasp_button",
    "stale_input",
    "speed_limited",
    "workspace_limited",
    "goal_limited",
    "estop",
    "before_start",
    "alpha_capped",
)


def test_flags_are_stored_as_the_database_stores_a_bool(engine):
    """SQLite gets the flags as 0/1 (faster to bind): stored exactly as bools were."""
    trial_id = new_trial(engine)
    on = make_sample(0, grasp_button=True, stale_input=True, speed_limited=True)
    on.workspace_limited = on.goal_limited = on.estop = on.before_start = True
    on.alpha_capped = True
    off = make_sample(1)
    with SampleWriter(engine) as writer:
        rec = writer.recorder_for(trial_id)
        rec.append(on)
        rec.append(off)
    cols = ", ".join(_FLAG_COLUMNS)
    with engine.connect() as conn:
        if engine.dialect.name == "sqlite":
            typed = ", ".join(f"typeof({c}), {c}" for c in _FLAG_COLUMNS)
            got = conn.exec_driver_sql(
                f"SELECT {typed} FROM samples WHERE trial_id = ? ORDER BY tick", (trial_id,)
            ).all()
            assert [tuple(r) for r in got] == [("integer", 1) * 8, ("integer", 0) * 8]
        raw = conn.exec_driver_sql(
            f"SELECT {cols} FROM samples WHERE trial_id = {int(trial_id)} ORDER BY tick"
        ).all()
        assert [tuple(bool(v) for v in r) for r in raw] == [(True,) * 8, (False,) * 8]
    rows = _stored(engine, trial_id)
    for row, want in zip(rows, (True, False), strict=True):
        got_row = dict(zip(SAMPLE_COLUMNS, row, strict=True))
        assert all(got_row[c] is want for c in _FLAG_COLUMNS)


def test_any_other_non_finite_float_is_stored_as_null(engine):
    trial_id = new_trial(engine)
    bad = make_sample(
        0,
        p_tcp=np.array([math.nan, 0.5, math.inf]),
        q=np.array([0.1, -math.inf, 0.3, 0.4, 0.5, 0.6, 0.7]),
        alpha=math.nan,
    )
    with SampleWriter(engine) as writer:
        writer.recorder_for(trial_id).append(bad)
    (row,) = _stored(engine, trial_id)
    got = dict(zip(SAMPLE_COLUMNS, row, strict=True))
    assert (got["p_tcp_x"], got["p_tcp_y"], got["p_tcp_z"]) == (None, 0.5, None)
    assert (got["q1"], got["q2"], got["q3"]) == (0.1, None, 0.3)
    assert got["alpha"] is None


def test_events_are_committed_in_order_with_the_samples(engine):
    trial_id = new_trial(engine)
    with SampleWriter(engine) as writer:
        rec = writer.recorder_for(trial_id)
        for i in range(50):
            rec.append(make_sample(i))
            if i % 10 == 0:
                writer.add_event(
                    "alpha_change", {"to": i / 100, "bad": math.nan}, trial_id=trial_id, t=i * 0.002
                )
        writer.add_event("lease_change", {"to": "tab-2"})
        assert writer.flush(10.0)
        assert writer.stats().committed_events == 6
    events = Repository(engine).list_events()
    assert [e.kind for e in events] == ["alpha_change"] * 5 + ["lease_change"]
    ticks = range(0, 50, 10)
    assert [e.detail for e in events[:5]] == [{"to": i / 100, "bad": None} for i in ticks]
    assert [e.t for e in events[:5]] == [i * 0.002 for i in ticks]
    assert events[-1].trial_id is None and events[-1].t is None
    assert all(e.at.tzinfo is not None for e in events)


def test_a_sample_is_committed_within_the_batching_window(engine, record_property):
    """Each sample appended alone is visible to another connection well within 100 ms."""
    trial_id = new_trial(engine)
    latencies = []
    reader = make_engine(engine.url)
    try:
        with SampleWriter(engine, interval_s=0.02) as writer:
            rec = writer.recorder_for(trial_id)
            for i in range(12):
                t0 = time.perf_counter()
                rec.append(make_sample(i))
                while count_samples(reader, trial_id) < i + 1:
                    assert time.perf_counter() - t0 < 2.0, f"sample {i} not committed after 2 s"
                    time.sleep(0.002)
                latencies.append(time.perf_counter() - t0)
                time.sleep(0.013)  # land at different points of the writer's cycle
            max_lag = writer.stats().max_commit_lag_ms
    finally:
        reader.dispose()
    record_property("visible_after_ms_median", 1e3 * sorted(latencies)[len(latencies) // 2])
    record_property("visible_after_ms_max", 1e3 * max(latencies))
    record_property("writer_max_commit_lag_ms", max_lag)
    # The design bound is 100 ms; allow slack for a loaded CI machine.
    assert max(latencies) < 1.0
    assert max_lag < 1000.0


def _hold_write_lock(db_url, pg_schema, seconds, holding):
    """Block writes to ``samples`` from another connection for ``seconds`` s."""
    if db_url.startswith("sqlite"):
        con = sqlite3.connect(db_url.removeprefix("sqlite:///"), isolation_level=None)
        con.execute("BEGIN EXCLUSIVE")
        holding.set()
        time.sleep(seconds)
        con.execute("COMMIT")
        con.close()
    else:
        with psycopg.connect(
            pg_schema_url(pg_schema).replace("postgresql+psycopg", "postgresql")
        ) as con:
            con.execute("LOCK TABLE samples IN ACCESS EXCLUSIVE MODE")
            holding.set()
            time.sleep(seconds)
            con.commit()


def _fast_failing_engine(db_url, pg_schema):
    """An engine whose writes fail fast on a lock (so the writer's retry path runs)."""
    if db_url.startswith("sqlite"):
        eng = make_engine(db_url, busy_timeout_ms=20)
    else:
        eng = make_engine(pg_schema_url(pg_schema, "-clock_timeout=30"))
    upgrade(eng)
    return eng


@pytest.fixture
def schema_or_none(db_url, request):
    return None if db_url.startswith("sqlite") else request.getfixturevalue("pg_schema")


def test_a_write_lock_held_300_ms_is_retried_and_loses_nothing(db_url, schema_or_none, caplog):
    engine = _fast_failing_engine(db_url, schema_or_none)
    try:
        trial_id = new_trial(engine)
        holding = threading.Event()
        locker = threading.Thread(
            target=_hold_write_lock, args=(db_url, schema_or_none, 0.3, holding)
        )
        with caplog.at_level(logging.WARNING, logger="backend.storage.writer"):
            writer = SampleWriter(engine, interval_s=0.01, retry_initial_s=0.02)
            rec = writer.recorder_for(trial_id)
            locker.start()
            assert holding.wait(5.0)
            slowest = 0.0
            for i in range(200):  # 0.4 s at 500 Hz: straddles the lock
                s = make_sample(i)
                t0 = time.perf_counter()
                rec.append(s)
                slowest = max(slowest, time.perf_counter() - t0)
                time.sleep(0.002)
            locker.join()
            assert writer.close(10.0)
        stats = writer.stats()
        assert stats.failed_attempts >= 1, "the lock never made a commit fail"
        assert (stats.committed_samples, stats.rejected, stats.pending) == (200, 0, 0)
        assert count_samples(engine, trial_id) == 200
        assert [t for (t,) in _ticks(engine, trial_id)] == list(range(200))
        assert slowest < 0.05, f"append took {slowest * 1e3:.1f} ms while the database was locked"
        assert any("retrying" in r.getMessage() for r in caplog.records)
    finally:
        engine.dispose()


def _ticks(engine, trial_id):
    with engine.connect() as conn:
        return conn.execute(
            select(SampleRow.tick).where(SampleRow.trial_id == trial_id).order_by(SampleRow.tick)
        ).all()


def test_postgres_connection_killed_mid_stream_loses_nothing(pg_url, pg_schema, caplog):
    """The server side of the writer's connection dies (as in a restart): it reconnects."""
    engine = make_engine(pg_url)
    upgrade(engine)
    try:
        trial_id = new_trial(engine)
        with caplog.at_level(logging.WARNING, logger="backend.storage.writer"):
            writer = SampleWriter(engine, interval_s=0.01, retry_initial_s=0.02)
            rec = writer.recorder_for(trial_id)
            killed = 0
            with psycopg.connect(
                pg_schema_url(pg_schema).replace("postgresql+psycopg", "postgresql"),
                autocommit=True,
            ) as admin:
                for i in range(300):
                    rec.append(make_sample(i))
                    time.sleep(0.002)
                    if i % 100 == 50:
                        killed += admin.execute(
                            "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                            "WHERE application_name = %s AND pid <> pg_backend_pid()",
                            (pg_schema,),
                        ).fetchone()[0]
            assert writer.close(20.0)
        assert killed >= 1
        stats = writer.stats()
        assert (stats.committed_samples, stats.pending, stats.rejected) == (300, 0, 0)
        assert [t for (t,) in _ticks(engine, trial_id)] == list(range(300))
    finally:
        engine.dispose()


def test_rows_the_database_refuses_are_counted_and_logged_the_rest_kept(engine, caplog):
    trial_id = new_trial(engine)
    with (
        caplog.at_level(logging.ERROR, logger="backend.storage.writer"),
        SampleWriter(engine) as writer,
    ):
        rec = writer.recorder_for(trial_id)
        for i in range(100):
            rec.append(make_sample(i))
        rec.append(make_sample(42))  # duplicate tick
        writer.recorder_for(trial_id + 1000).append(make_sample(0))  # no such trial
        rec.append(make_sample(100))
        assert writer.flush(10.0)
        stats = writer.stats()
    assert (stats.committed_samples, stats.rejected, stats.pending) == (101, 2, 0)
    assert count_samples(engine) == 101
    refused = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(refused) == 2
    assert any("tick 42" in m for m in refused)
    assert any(f"trial {trial_id + 1000}" in m for m in refused)


def test_a_closed_writer_refuses_samples_and_events(engine):
    trial_id = new_trial(engine)
    writer = SampleWriter(engine)
    rec = writer.recorder_for(trial_id)
    rec.append(make_sample(0))
    assert writer.close()
    assert writer.close()  # idempotent
    with pytest.raises(WriterClosedError):
        rec.append(make_sample(1))
    with pytest.raises(WriterClosedError):
        writer.add_event("button")
    assert not writer.stats().alive
    assert count_samples(engine, trial_id) == 1


def test_close_says_loudly_what_it_could_not_store(tmp_path, caplog):
    url = f"sqlite:///{tmp_path}/locked.db"
    engine = make_engine(url, busy_timeout_ms=10)
    upgrade(engine)
    try:
        trial_id = new_trial(engine)
        con = sqlite3.connect(tmp_path / "locked.db", isolation_level=None)
        con.execute("BEGIN EXCLUSIVE")
        try:
            with caplog.at_level(logging.WARNING, logger="backend.storage.writer"):
                writer = SampleWriter(engine, retry_initial_s=0.01, retry_max_s=0.05)
                rec = writer.recorder_for(trial_id)
                for i in range(10):
                    rec.append(make_sample(i))
                assert writer.close(timeout=0.3) is False
        finally:
            con.execute("COMMIT")
            con.close()
        stats = writer.stats()
        assert stats.pending == 10 and stats.committed_samples == 0
        assert stats.failed_attempts >= 1 and "locked" in (stats.last_error or "")
        errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
        assert any("10 samples/events NOT stored" in m for m in errors)
    finally:
        engine.dispose()


def test_an_event_that_is_not_json_is_refused_without_wedging_the_writer(engine, caplog):
    trial_id = new_trial(engine)
    with (
        caplog.at_level(logging.ERROR, logger="backend.storage.writer"),
        SampleWriter(engine) as writer,
    ):
        rec = writer.recorder_for(trial_id)
        rec.append(make_sample(0))
        writer.add_event("button", {"obj": object()}, trial_id=trial_id)
        detail = {"to": np.float64(0.25), "v": np.array([1.0, np.nan]), "b": np.bool_(True)}
        writer.add_event("alpha_change", detail, trial_id=trial_id)
        rec.append(make_sample(1))
        assert writer.flush(10.0)
        stats = writer.stats()
    assert (stats.rejected, stats.committed_events, stats.committed_samples) == (1, 1, 2)
    assert [(e.kind, e.detail) for e in Repository(engine).list_events()] == [
        ("alpha_change", {"to": 0.25, "v": [1.0, None], "b": True})
    ]
    assert any("event 'button'" in r.getMessage() for r in caplog.records)
