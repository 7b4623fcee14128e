"""Engines, sessions and schema migrations for the study database.

``make_engine(url)`` makes an engine tuned per database: on SQLite every new
connection gets WAL journaling (readers never block the writer),
``synchronous=NORMAL`` (a commit survives a crash of the process; only a power
loss can take the last commits), a busy timeout and foreign keys. PostgreSQL is
used as configured, with a liveness check when a pooled connection is reused
(``pool_pre_ping``), so a restarted server costs one failed attempt, not a
wedged pool.

``upgrade(engine_or_url)`` runs the Alembic migrations under ``migrations/`` to
head in-process. The database URL defaults to ``sqlite:///<data dir>/soalab.db``
(data dir: ``$SOALAB_DATA_DIR``, else ``./data``); ``$SOALAB_DATABASE_URL``
overrides the whole URL.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

#: The repository root (where ``alembic.ini`` and ``migrations/`` live).
REPO_ROOT = Path(__file__).resolve().parents[2]
MIGRATIONS_DIR = REPO_ROOT / "migrations"
#: How long an SQLite connection waits for another's write lock before failing (ms).
DEFAULT_BUSY_TIMEOUT_MS = 5000


def default_data_dir() -> Path:
    """Where SoA Lab keeps its files: ``$SOALAB_DATA_DIR``, else ``./data``."""
    return Path(os.environ.get("SOALAB_DATA_DIR", "data"))


def default_database_url() -> str:
    """``$SOALAB_DATABASE_URL``, else ``sqlite:///<data dir>/soalab.db``."""
    url = os.environ.get("SOALAB_DATABASE_URL")
    if url:
        return url
    return f"sqlite:///{default_data_dir() / 'soalab.db'}"


def normalize_url(url: str | URL) -> URL:
    """Parse ``url``; a bare ``postgresql://`` URL gets the psycopg (3) driver."""
    u = make_url(url)
    if u.drivername in ("postgresql", "postgres"):
        u = u.set(drivername="postgresql+psycopg")
    return u


def _finite_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN/inf)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    return value


def _json_default(value: Any) -> Any:
    """numpy scalars and arrays as plain Python values; anything else is an error."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def json_dumps(value: Any) -> str:
    """Serialize ``value`` for a JSON column: compact, NaN/inf as null, non-ASCII kept.

    numpy scalars and arrays are accepted (as their Python values).
    """
    opts: dict[str, Any] = {
        "allow_nan": False,
        "separators": (",", ":"),
        "ensure_ascii": False,
        "default": _json_default,
    }
    try:
        return json.dumps(value, **opts)
    except ValueError:
        plain = json.loads(json.dumps(value, allow_nan=True, default=_json_default))
        return json.dumps(_finite_json(plain), **opts)


#: SQLite's driver adapter for None: returns None (bound as NULL, as without it). Without
#: one, the driver looks for one on every NULL parameter, and failing to find it costs an
#: AttributeError raised and cleared inside it (a samples row binds about three NULLs:
#: about 1 us of the row's ~7 us insert). ``{}.get`` is a C callable returning None.
_NO_ADAPTERS: dict[Any, None] = {}
_NONE_AS_NULL = _NO_ADAPTERS.get


def make_engine(
    url: str | URL | None = None,
    *,
    busy_timeout_ms: int = DEFAULT_BUSY_TIMEOUT_MS,
    echo: bool = False,
    **kwargs: Any,
) -> Engine:
    """An engine for ``url`` (default: ``default_database_url()``), tuned per database.

    SQLite: a file URL's directory is created if missing; each connection runs
    ``journal_mode=WAL``, ``synchronous=NORMAL``, ``busy_timeout=busy_timeout_ms``
    (ms) and ``foreign_keys=ON``. An in-memory SQLite database is private to one
    connection, so the background writer cannot use it: use a file.
    PostgreSQL: ``pool_pre_ping``. Extra ``kwargs`` go to ``create_engine``.
    """
    u = normalize_url(url if url is not None else default_database_url())
    kwargs.setdefault("json_serializer", json_dumps)
    if u.get_backend_name() == "sqlite":
        # Process-wide, and the same values stored: None binds as NULL either way.
        sqlite3.register_adapter(type(None), _NONE_AS_NULL)
        if u.database and u.database != ":memory:" and not u.database.startswith("file:"):
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        connect_args = dict(kwargs.pop("connect_args", {}))
        connect_args.setdefault("timeout", busy_timeout_ms / 1000.0)
        connect_args.setdefault("check_same_thread", False)
        engine = create_engine(u, echo=echo, connect_args=connect_args, **kwargs)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            try:
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=NORMAL")
                cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
                cur.execute("PRAGMA foreign_keys=ON")
            finally:
                cur.close()

        return engine
    if u.get_backend_name() == "postgresql":
        kwargs.setdefault("pool_pre_ping", True)
    return create_engine(u, echo=echo, **kwargs)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions on ``engine`` whose objects stay readable after commit."""
    return sessionmaker(bind=engine, expire_on_commit=False)


def alembic_config(url: str | URL | None = None) -> Config:
    """An Alembic ``Config`` for ``migrations/`` (no ini file needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url is not None:
        cfg.set_main_option(
            "sqlalchemy.url",
            normalize_url(url).render_as_string(hide_password=False).replace("%", "%%"),
        )
    return cfg


def upgrade(engine_or_url: Engine | str | URL, revision: str = "head") -> None:
    """Migrate the database to ``revision`` (default: the newest), in this process."""
    engine = engine_or_url if isinstance(engine_or_url, Engine) else make_engine(engine_or_url)
    try:
        _migrate(engine, lambda cfg: command.upgrade(cfg, revision))
        log.info("database %s at revision %s", engine.url.render_as_string(), revision)
    finally:
        if engine is not engine_or_url:
            engine.dispose()


def _migrate(engine: Engine, run: Callable[[Config], None]) -> None:
    """Run a migration command in one transaction.

    On SQLite, rebuilding a table (Alembic's batch mode, needed to add a
    foreign key) would cascade deletes through the foreign keys: enforcement
    is switched off for the migration (outside the transaction, where SQLite
    honours it), the transaction is begun explicitly so the DDL is atomic, and
    ``PRAGMA foreign_key_check`` must find nothing before it commits.
    """
    cfg = alembic_config()
    if engine.dialect.name != "sqlite":
        with engine.begin() as conn:
            cfg.attributes["connection"] = conn
            run(cfg)
        return
    with engine.connect() as conn:
        conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
        try:
            conn.exec_driver_sql("BEGIN IMMEDIATE")
            cfg.attributes["connection"] = conn
            run(cfg)
            broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
            if broken:
                raise RuntimeError(f"migration left broken foreign keys: {broken[:5]}")
            conn.commit()
        except BaseException:
            conn.rollback()
            raise
        finally:
            conn.exec_driver_sql("PRAGMA foreign_keys=ON")
            conn.commit()


def downgrade(engine_or_url: Engine | str | URL, revision: str = "base") -> None:
    """Migrate the database down to ``revision`` (default: empty), in this process."""
    engine = engine_or_url if isinstance(engine_or_url, Engine) else make_engine(engine_or_url)
    try:
        _migrate(engine, lambda cfg: command.downgrade(cfg, revision))
    finally:
        if engine is not engine_or_url:
            engine.dispose()


def current_revision(engine: Engine) -> str | None:
    """The Alembic revision the database is at (None when never migrated)."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()
