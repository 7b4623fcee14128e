"""Storage test fixtures: every database test runs on a temporary SQLite file and on PostgreSQL.

PostgreSQL is ``$SOALAB_TEST_POSTGRES_URL``, else an embedded server the test run
starts for itself (``tests/_postgres.py``). Each test gets a schema of its own, created
before and dropped after (``search_path`` in the URL), so tests never see each other's tables.
An unreachable PostgreSQL fails the tests that need it; it never skips them.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import psycopg
import pytest
from sqlalchemy import Engine
from sqlalchemy.engine import make_url

from backend.storage.db import make_engine, upgrade
from tests._postgres import postgres_url


def _pg_conninfo() -> str:
    return (
        make_url(postgres_url()).set(drivername="postgresql").render_as_string(hide_password=False)
    )


def pg_schema_url(schema: str, *options: str) -> str:
    """The tests' PostgreSQL URL, ``search_path`` set to ``schema`` (and more ``-c`` options)."""
    opts = " ".join((f"-csearch_path={schema}", *options))
    return (
        make_url(postgres_url())
        .update_query_dict({"options": opts})
        .render_as_string(hide_password=False)
    )


@pytest.fixture
def pg_schema() -> Iterator[str]:
    """A fresh, empty PostgreSQL schema for one test (dropped after)."""
    schema = f"soalab_test_{uuid.uuid4().hex[:12]}"
    try:
        conn = psycopg.connect(_pg_conninfo(), autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as exc:
        pytest.fail(f"PostgreSQL is needed at {postgres_url()} and is not reachable: {exc}")
    with conn:
        conn.execute(f'CREATE SCHEMA "{schema}"')
        try:
            yield schema
        finally:
            conn.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE pid <> pg_backend_pid() AND datname = current_database() "
                "AND application_name = %s",
                (schema,),
            )
            conn.execute(f'DROP SCHEMA "{schema}" CASCADE')


@pytest.fixture
def pg_url(pg_schema: str) -> str:
    """A PostgreSQL URL whose tables live in this test's own schema."""
    return pg_schema_url(pg_schema, f"-capplication_name={pg_schema}")


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: os.PathLike[str]) -> str:
    """The URL of an empty database: a temporary SQLite file, or a fresh PostgreSQL schema."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path}/soalab.db"
    return str(request.getfixturevalue("pg_url"))


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    """An engine on ``db_url``, migrated to head."""
    eng = make_engine(db_url)
    upgrade(eng)
    try:
        yield eng
    finally:
        eng.dispose()
