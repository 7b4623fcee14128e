"""Simulation test fixtures: the storage tests' databases (SQLite and PostgreSQL)."""

from __future__ import annotations

from tests.storage.conftest import db_url, pg_schema, pg_url

__all__ = ["db_url", "pg_schema", "pg_url"]
