"""Alembic: empty database to head on SQLite and PostgreSQL, schema equal to the models."""

from __future__ import annotations

import sqlite3

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text

from backend.storage.db import (
    alembic_config,
    current_revision,
    default_database_url,
    downgrade,
    make_engine,
    normalize_url,
    upgrade,
)
from backend.storage.models import Base

HEAD = ScriptDirectory.from_config(alembic_config()).get_current_head()


def test_there_is_one_head_and_it_is_the_object_pose_revision():
    assert HEAD == "0007"


def test_upgrade_from_empty_to_head_gives_the_models_schema(db_url):
    engine = make_engine(db_url)
    try:
        assert current_revision(engine) is None
        assert inspect(engine).get_table_names() == []
        upgrade(engine)
        assert current_revision(engine) == HEAD
        assert set(inspect(engine).get_table_names()) == {
            "alembic_version",
            "trials",
            "samples",
            "events",
            "participants",
            "sessions",
            "survey_responses",
        }
        with engine.connect() as conn:
            diff = compare_metadata(
                MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata
            )
        assert diff == []
        upgrade(engine)  # at head already: nothing to do
        assert current_revision(engine) == HEAD
    finally:
        engine.dispose()


def test_downgrade_to_base_drops_everything_and_upgrade_by_url_works(db_url):
    upgrade(db_url)
    downgrade(db_url)
    engine = make_engine(db_url)
    try:
        assert set(inspect(engine).get_table_names()) == {"alembic_version"}
        assert current_revision(engine) is None
        upgrade(engine)
        assert current_revision(engine) == HEAD
    finally:
        engine.dispose()


def test_samples_primary_key_is_trial_and_tick(engine):
    pk = inspect(engine).get_pk_constraint("samples")
    assert pk["constrained_columns"] == ["trial_id", "tick"]
    fks = inspect(engine).get_foreign_keys("samples")
    assert [(fk["referred_table"], fk["constrained_columns"]) for fk in fks] == [
        ("trials", ["trial_id"])
    ]


def test_sqlite_connections_get_wal_normal_sync_busy_timeout_and_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/sub/dir/x.db", busy_timeout_ms=1234)
    try:
        with engine.connect() as conn:
            pragma = {
                name: conn.exec_driver_sql(f"PRAGMA {name}").scalar()
                for name in ("journal_mode", "synchronous", "busy_timeout", "foreign_keys")
            }
        assert pragma == {
            "journal_mode": "wal",
            "synchronous": 1,  # NORMAL
            "busy_timeout": 1234,
            "foreign_keys": 1,
        }
    finally:
        engine.dispose()
    # WAL is a property of the file: a plain connection sees it too.
    with sqlite3.connect(tmp_path / "sub" / "dir" / "x.db") as con:
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_default_url_is_the_sqlite_file_in_the_data_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("SOALAB_DATABASE_URL", raising=False)
    monkeypatch.setenv("SOALAB_DATA_DIR", str(tmp_path / "d"))
    assert default_database_url() == f"sqlite:///{tmp_path}/d/soalab.db"
    monkeypatch.setenv("SOALAB_DATABASE_URL", "postgresql://u@h/db")
    assert default_database_url() == "postgresql://u@h/db"
    assert normalize_url("postgresql://u@h/db").drivername == "postgresql+psycopg"


def test_in_memory_sqlite_is_refused_by_the_writer():
    from backend.storage.writer import SampleWriter  # noqa: PLC0415

    engine = make_engine("sqlite://")
    try:
        with pytest.raises(ValueError, match="in-memory"):
            SampleWriter(engine)
    finally:
        engine.dispose()


def test_upgrade_from_0001_keeps_every_trial_sample_and_event(db_url):
    """The study revision rebuilds trials on SQLite: nothing may cascade away."""
    upgrade(db_url, "0001")
    engine = make_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO trials (id, task, goal, alpha_mode, alpha_initial, "
                    "control_rate_hz, robot, settings, started_at, status) VALUES "
                    "(1, 'cylinder', 'near', 'dial', 0.5, 500, 'twin', '{}', "
                    "'2026-01-01 00:00:00', 'ok')"
                )
            )
            cols = ", ".join(
                c
                for c in (
                    "grasp_button",
                    "grasp_phase",
                    "stale_input",
                    "speed_limited",
                    "workspace_limited",
                    "goal_limited",
                    "estop",
                )
            )
            for tick in range(3):
                conn.execute(
                    text(
                        f"INSERT INTO samples (trial_id, tick, {cols}) "
                        "VALUES (1, :tick, false, 'idle', false, false, false, false, false)"
                    ),
                    {"tick": tick},
                )
            conn.execute(
                text(
                    "INSERT INTO events (trial_id, at, kind, detail) "
                    "VALUES (1, '2026-01-01 00:00:01', 'button', '{}')"
                )
            )
        upgrade(engine)
        assert current_revision(engine) == HEAD
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM samples")).scalar_one() == 3
            assert conn.execute(text("SELECT count(*) FROM events")).scalar_one() == 1
            assert conn.execute(text("SELECT session_id FROM trials")).scalar_one() is None
            fks = {fk["name"] for fk in inspect(conn).get_foreign_keys("trials")}
            assert "fk_trials_session_id" in fks
            if conn.dialect.name == "sqlite":
                assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar_one() == 1
    finally:
        engine.dispose()


def test_upgrade_from_0002_marks_every_existing_sample_as_of_the_trial_proper(db_url):
    """0003 adds samples.before_start: the samples stored before it are all false."""
    upgrade(db_url, "0002")
    engine = make_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO trials (id, task, goal, alpha_mode, alpha_initial, "
                    "control_rate_hz, robot, settings, started_at, status) VALUES "
                    "(1, 'cylinder', 'near', 'dial', 0.5, 500, 'twin', '{}', "
                    "'2026-01-01 00:00:00', 'ok')"
                )
            )
            for tick in range(3):
                conn.execute(
                    text(
                        "INSERT INTO samples (trial_id, tick, grasp_button, grasp_phase, "
                        "stale_input, speed_limited, workspace_limited, goal_limited, estop) "
                        "VALUES (1, :tick, false, 'idle', false, false, false, false, false)"
                    ),
                    {"tick": tick},
                )
        upgrade(engine)
        assert current_revision(engine) == HEAD
        with engine.connect() as conn:
            marks = conn.execute(text("SELECT before_start FROM samples ORDER BY tick")).scalars()
            assert [bool(m) for m in marks] == [False, False, False]
        downgrade(engine, "0002")
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM samples")).scalar_one() == 3
            assert "before_start" not in {c["name"] for c in inspect(conn).get_columns("samples")}
    finally:
        engine.dispose()


def test_upgrade_from_0002_fills_the_new_measures_from_the_samples(db_url):
    """0004 fills old trials from their samples: changes recounted, a constant alpha exact."""
    upgrade(db_url, "0002")
    engine = make_engine(db_url)
    trial = (
        "INSERT INTO trials (id, task, goal, alpha_mode, alpha_initial, control_rate_hz, robot, "
        "settings, started_at, status, alpha_changes, alpha_mean, alpha_std) VALUES "
        "(:id, 'cylinder', 'near', 'dial', 0.5, 500, 'twin', '{}', '2026-01-01 00:00:00', 'ok', "
        ":changes, :mean, :std)"
    )
    sample = (
        "INSERT INTO samples (trial_id, tick, t, alpha, p_tcp_x, p_tcp_y, p_tcp_z, grasp_button, "
        "grasp_phase, stale_input, speed_limited, workspace_limited, goal_limited, estop) VALUES "
        "(:trial, :tick, :t, :alpha, :x, 0, 0, false, :phase, false, false, false, false, false)"
    )
    try:
        with engine.begin() as conn:
            # Trial 1: six changed ticks in a row (one change), a grasp after 0.3 m.
            conn.execute(text(trial), {"id": 1, "changes": 6, "mean": 0.6, "std": 0.1})
            # Trial 2: a constant alpha whose stored std was a rounding residue.
            conn.execute(
                text(trial), {"id": 2, "changes": 0, "mean": 0.30000000000000004, "std": 1e-16}
            )
            # Trial 3: no samples.
            conn.execute(text(trial), {"id": 3, "changes": None, "mean": None, "std": None})
            rows = [
                (
                    1,
                    k,
                    k * 0.002,
                    0.5 + 0.05 * k if k < 7 else 0.8,
                    k * 0.1 if k < 4 else 0.35,
                    "idle" if k < 4 else "approach",
                )
                for k in range(8)
            ] + [(2, k, k * 0.002, 0.3, 0.0, "idle") for k in range(4)]
            for tid, tick, t, alpha, x, phase in rows:
                conn.execute(
                    text(sample),
                    {"trial": tid, "tick": tick, "t": t, "alpha": alpha, "x": x, "phase": phase},
                )
        upgrade(engine)
        assert current_revision(engine) == HEAD
        cols = (
            "alpha_changes, alpha_mean, alpha_std, alpha_start, alpha_min, alpha_max, "
            "alpha_final, alpha_perceptible_change, path_length_to_grasp_m, "
            "grasp_success_first_close"
        )
        with engine.connect() as conn:
            got = {
                r[0]: r[1:]
                for r in conn.execute(text(f"SELECT id, {cols} FROM trials ORDER BY id"))
            }
        one = got[1]
        assert one[0] == 1 and one[3:7] == (0.5, 0.5, 0.8, 0.8)
        assert bool(one[7]) is True and one[8] == pytest.approx(0.3, abs=1e-12)
        assert one[9] is None  # the samples cannot tell the first-closing verdict
        two = got[2]
        assert two[:3] == (0, 0.3, 0.0) and bool(two[7]) is False
        assert got[3] == (None,) * 10
    finally:
        engine.dispose()


def test_upgrade_from_0004_keeps_samples_with_null_measured_velocity_and_downgrades(db_url):
    """0005 appends v_measured_x/y/z: older samples stay, with NULL there; 0004 drops them."""
    upgrade(db_url, "0004")
    engine = make_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO trials (id, task, goal, alpha_mode, alpha_initial, "
                    "control_rate_hz, robot, settings, started_at, status) VALUES "
                    "(1, 'cylinder', 'near', 'dial', 0.5, 500, 'twin', '{}', "
                    "'2026-01-01 00:00:00', 'ok')"
                )
            )
            for tick in range(3):
                conn.execute(
                    text(
                        "INSERT INTO samples (trial_id, tick, v_sent_x, grasp_button, "
                        "grasp_phase, stale_input, speed_limited, workspace_limited, "
                        "goal_limited, estop) VALUES (1, :tick, 0.05, false, 'idle', false, "
                        "false, false, false, false)"
                    ),
                    {"tick": tick},
                )
        upgrade(engine, "0005")
        assert current_revision(engine) == "0005"
        columns = [c["name"] for c in inspect(engine).get_columns("samples")]
        assert columns[-3:] == ["v_measured_x", "v_measured_y", "v_measured_z"]
        with engine.connect() as conn:
            rows = conn.execute(
                text("SELECT v_sent_x, v_measured_x, v_measured_y, v_measured_z FROM samples")
            ).all()
        assert [tuple(r) for r in rows] == [(0.05, None, None, None)] * 3
        downgrade(engine, "0004")
        columns = [c["name"] for c in inspect(engine).get_columns("samples")]
        assert "v_measured_x" not in columns
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM samples")).scalar_one() == 3
    finally:
        engine.dispose()


def test_upgrade_from_0005_gives_old_trials_the_papers_assistance_and_downgrades(db_url):
    """0006 appends the assistance columns: old trials read as no cap and a known goal."""
    upgrade(db_url, "0005")
    engine = make_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO trials (id, task, goal, alpha_mode, alpha_initial, "
                    "control_rate_hz, robot, settings, started_at, status) VALUES "
                    "(1, 'cylinder', 'near', 'dial', 0.5, 500, 'twin', '{}', "
                    "'2026-01-01 00:00:00', 'ok')"
                )
            )
            for tick in range(3):
                conn.execute(
                    text(
                        "INSERT INTO samples (trial_id, tick, alpha, grasp_button, "
                        "grasp_phase, stale_input, speed_limited, workspace_limited, "
                        "goal_limited, estop) VALUES (1, :tick, 0.5, false, 'idle', false, "
                        "false, false, false, false)"
                    ),
                    {"tick": tick},
                )
        upgrade(engine)
        assert current_revision(engine) == HEAD
        with engine.connect() as conn:
            trial = conn.execute(
                text(
                    "SELECT alpha_cap, theta_max_rad, goal_source, goal_candidates, "
                    "goal_threshold FROM trials"
                )
            ).one()
            samples = conn.execute(
                text(
                    "SELECT alpha, alpha_used, alpha_capped, goal_posterior_1, goal_inferred "
                    "FROM samples"
                )
            ).all()
        assert tuple(trial) == ("none", None, "known", None, None)
        assert [(r[0], r[1], bool(r[2]), r[3], r[4]) for r in samples] == [
            (0.5, None, False, None, None)
        ] * 3
        downgrade(engine, "0005")
        assert "alpha_cap" not in [c["name"] for c in inspect(engine).get_columns("trials")]
        assert "alpha_used" not in [c["name"] for c in inspect(engine).get_columns("samples")]
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM samples")).scalar_one() == 3
            assert conn.execute(text("SELECT count(*) FROM trials")).scalar_one() == 1
    finally:
        engine.dispose()


def test_upgrade_from_0006_appends_the_object_pose_as_null_and_downgrades(db_url):
    """0007 appends the object pose to samples: NULL in older samples, rows kept going back."""
    upgrade(db_url, "0006")
    engine = make_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO trials (id, task, goal, alpha_mode, alpha_initial, "
                    "control_rate_hz, robot, settings, started_at, status) VALUES "
                    "(1, 'cylinder', 'near', 'dial', 0.5, 500, 'twin', '{}', "
                    "'2026-01-01 00:00:00', 'ok')"
                )
            )
            for tick in range(3):
                conn.execute(
                    text(
                        "INSERT INTO samples (trial_id, tick, q1, grasp_button, "
                        "grasp_phase, stale_input, speed_limited, workspace_limited, "
                        "goal_limited, estop) VALUES (1, :tick, 0.25, false, 'idle', false, "
                        "false, false, false, false)"
                    ),
                    {"tick": tick},
                )
        upgrade(engine, "0007")
        pose = [
            "object_x",
            "object_y",
            "object_z",
            "object_quat_w",
            "object_quat_x",
            "object_quat_y",
            "object_quat_z",
        ]
        columns = [c["name"] for c in inspect(engine).get_columns("samples")]
        assert columns[-7:] == pose
        with engine.connect() as conn:
            rows = conn.execute(text(f"SELECT q1, {', '.join(pose)} FROM samples")).all()
        assert [tuple(r) for r in rows] == [(0.25, *([None] * 7))] * 3
        downgrade(engine, "0006")
        columns = [c["name"] for c in inspect(engine).get_columns("samples")]
        assert not set(pose) & set(columns)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM samples")).scalar_one() == 3
    finally:
        engine.dispose()
