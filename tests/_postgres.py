"""The PostgreSQL the tests run on: ``$SOALAB_TEST_POSTGRES_URL``, else one of their own.

With the variable set (``.ci/run`` sets it to the machine's server) the tests use that
server. Without it, the first test that needs PostgreSQL starts an embedded server
(``pgserver``, which bundles the binaries) in a temporary directory, listening on a Unix
socket only; ``tests/conftest.py`` stops it and deletes its data when the run ends.

Run as root, ``pgserver`` runs the server as a system user of its own (``pgserver``,
created with ``useradd`` the first time) because PostgreSQL refuses to run as root.
"""

from __future__ import annotations

import os
import tempfile
import threading
import warnings
from typing import Any

from sqlalchemy.engine import make_url

URL_ENV = "SOALAB_TEST_POSTGRES_URL"

_lock = threading.Lock()
_server: Any = None
_url: str | None = None


def postgres_url() -> str:
    """The SQLAlchemy URL of the tests' PostgreSQL (starts the embedded one on first call)."""
    global _server, _url  # noqa: PLW0603 - one server per test run
    with _lock:
        if _url is not None:
            return _url
        from_env = os.environ.get(URL_ENV)
        if from_env:
            _url = from_env
            return _url
        with warnings.catch_warnings():
            # platformdirs warns at import when XDG_RUNTIME_DIR is unset (containers, CI).
            warnings.simplefilter("ignore")
            import pgserver  # noqa: PLC0415 - only when no URL is given

            pgdata = tempfile.mkdtemp(prefix="soalab-test-pg-")
            try:
                _server = pgserver.get_server(pgdata, cleanup_mode="delete")
            except Exception as exc:
                raise RuntimeError(
                    f"could not start the embedded PostgreSQL (pgserver) in {pgdata}: {exc}; "
                    f"set {URL_ENV} to a server the tests may use instead"
                ) from exc
            uri = _server.get_uri()
        # postgresql://postgres:@/postgres?host=/tmp/... -> the psycopg driver, no empty password
        _url = (
            make_url(uri)
            .set(drivername="postgresql+psycopg", password=None)
            .render_as_string(hide_password=False)
        )
        return _url


def stop_embedded_postgres() -> None:
    """Stop the embedded server (if this run started one) and delete its data."""
    global _server, _url
    with _lock:
        if _server is None:
            return
        server, _server, _url = _server, None, None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            server.cleanup()
