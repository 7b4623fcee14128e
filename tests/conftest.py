"""Shared fixtures: one connected twin per test session (building the model is the slow part)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from hypothesis import settings

from backend.robots.twin import TwinRobot
from tests._postgres import stop_embedded_postgres

# Property tests check behaviour, not speed: hypothesis's per-example deadline (200 ms)
# is a timing check, and on a loaded 2-core machine it fails examples that are correct.
settings.register_profile("soalab", deadline=None)
settings.load_profile("soalab")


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
