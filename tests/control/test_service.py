"""The control service on the twin and a real database: the dial's start, rehearsals.

Every test runs on a SQLite file and on a PostgreSQL schema of its own.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

import pytest
from annotated_types import Le

from backend.config import Settings
from backend.control.loop import Clock, RealTimeClock
from backend.control.service import ControlService, TrialSpec
from backend.robots.twin import TwinRobot
from backend.storage.store import DatabaseTrialStore
from tests.storage.conftest import db_url, pg_schema, pg_url

__all__ = ["db_url", "pg_schema", "pg_url"]

#: Wall seconds to wait for a trial to end on a loaded machine.
TRIAL_TIMEOUT_S = 90.0


def max_rehearsal_speed() -> float:
    """The highest ``rehearsal_speed`` the settings accept."""
    limits = [m.le for m in Settings.model_fields["rehearsal_speed"].metadata if isinstance(m, Le)]
    assert limits, "rehearsal_speed has no upper limit"
    return float(limits[0])


class Ends:
    """Collects the service's trial-end reports; ``wait(trial_id)`` for one of them."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.reports: dict[int, tuple[str, bool | None]] = {}

    def __call__(self, trial_id: int, status: str, grasp_success: bool | None) -> None:
        with self._cond:
            self.reports[trial_id] = (status, grasp_success)
            self._cond.notify_all()

    def wait(self, trial_id: int, timeout_s: float = TRIAL_TIMEOUT_S) -> tuple[str, bool | None]:
        with self._cond:
            assert self._cond.wait_for(lambda: trial_id in self.reports, timeout_s), (
                f"trial {trial_id} did not end within {timeout_s} s"
            )
            return self.reports[trial_id]


@pytest.fixture
def open_service(db_url: str) -> Iterator[Callable[..., tuple[ControlService, Ends]]]:
    """Starts a control service on the test's database (closed after the test)."""
    opened: list[tuple[ControlService, DatabaseTrialStore]] = []

    def make(*, clock: Clock | None = None, rehearsal: bool = False) -> tuple[ControlService, Ends]:
        store = DatabaseTrialStore.open(db_url)
        service = ControlService(
            TwinRobot(control_rate_hz=500.0),
            store,
            clock=clock or RealTimeClock(spin_s=0.0),
            rehearsal=rehearsal,
        )
        ends = Ends()
        service.add_trial_end_listener(ends)
        opened.append((service, store))
        service.start()
        return service, ends

    try:
        yield make
    finally:
        for service, store in opened:
            try:
                service.shutdown()
            finally:
                store.close()


def test_rehearsal_trials_finish_at_the_highest_rehearsal_speed(open_service):
    speed = max_rehearsal_speed()
    service, ends = open_service(clock=RealTimeClock(speed=speed, spin_s=0.0), rehearsal=True)
    for task, goal in (("cylinder", "near"), ("tomato_paste", "default"), ("cylinder", "far")):
        trial_id = service.start_trial(TrialSpec(task, goal, "dial", 0.5))
        status, _ = ends.wait(trial_id)
        assert status == "ok", f"{task}/{goal} at {speed:g}x ended {status}"
