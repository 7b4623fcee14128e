"""Shared fixtures: one connected twin per test session (building the model is the slow part)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from backend.robots.twin import TwinRobot
from tests._postgres import stop_embedded_postgres


@pytest.fixture(scope="session")
def twin_robot() -> Iterator[TwinRobot]:
    """A connected twin driver at 500 Hz; each test resets it to its own task."""
    robot = TwinRobot(control_rate_hz=500.0)
    robot.connect()
    yield robot
    robot.disconnect()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Stop the embedded PostgreSQL if this run started one (``tests/_postgres.py``)."""
    stop_embedded_postgres()
