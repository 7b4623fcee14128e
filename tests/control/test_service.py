"""The control service on the twin and a real database: the dial's start, rehearsals.

Every test runs on a SQLite file and on a PostgreSQL schema of its own.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from annotated_types import Le
from sqlalchemy import select

from backend.config import Settings
from backend.control.loop import Clock, RealTimeClock
from backend.control.service import (
    DIAL_START_TOLERANCE,
    ControlService,
    DialNotAtStartError,
    TrialSpec,
    wait_until,
)
from backend.robots.twin import TwinRobot
from backend.storage.models import SampleRow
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


class Page:
    """A driving page as ``frontend/input.js`` is one: it sends its input at 100 Hz.

    Its dial is relative (the keyboard) or absolute (a throttle). A relative
    page applies each dial reset it sees in the live state (``apply_reset``),
    as the real page does with every state message, and sends the epoch it applied.
    """

    def __init__(self, service: ControlService, *, absolute: bool = False) -> None:
        self.service = service
        self.absolute = absolute
        self.alpha = 0.5
        self.epoch = service.hub.dial_status().epoch
        self.errors: list[BaseException] = []
        self._stop = threading.Event()
        service.hub.connect("page")
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def apply_reset(self) -> None:
        dial = self.service.snapshot()["dial"]
        if not self.absolute and dial["epoch"] > self.epoch:
            self.alpha, self.epoch = dial["alpha"], dial["epoch"]

    def message(self) -> dict[str, Any]:
        return {
            "x": 0.0,
            "y": 0.0,
            "twist": 0.0,
            "grasp": False,
            "alpha": self.alpha,
            "dial": "absolute" if self.absolute else "relative",
            "dial_epoch": self.epoch,
        }

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.service.hub.put("page", self.message())
            except BaseException as exc:
                self.errors.append(exc)
                return
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        assert not self.errors, self.errors


def samples_of(store: DatabaseTrialStore, trial_id: int) -> list[Any]:
    """The trial's committed samples (tick, alpha, before_start, p_tcp), in tick order."""
    assert store.flush()
    s = SampleRow
    with store.engine.connect() as conn:
        return list(
            conn.execute(
                select(
                    s.tick,
                    s.alpha,
                    s.before_start,
                    s.p_tcp_x,
                    s.p_tcp_y,
                    s.p_tcp_z,
                    s.t.label("t_s"),
                )
                .where(s.trial_id == trial_id)
                .order_by(s.tick)
            )
        )


def store_of(service: ControlService) -> DatabaseTrialStore:
    assert isinstance(service.store, DatabaseTrialStore)
    return service.store


DIAL = TrialSpec("cylinder", "near", "dial", 0.5)


def test_a_dial_left_at_08_starts_the_next_dial_trial_at_05(open_service):
    service, ends = open_service()
    page = Page(service)
    first = service.start_trial(DIAL)
    page.apply_reset()
    page.alpha = 0.8  # the participant turns the dial up during the first trial
    assert wait_until(lambda: service.loop.alpha == 0.8, 5.0)
    service.stop_trial("aborted")
    ends.wait(first)

    # The page still reads 0.8 and sends it; the next trial's dial starts at 0.5 anyway.
    second = service.start_trial(DIAL)
    time.sleep(0.3)
    assert service.loop.alpha == 0.5
    page.apply_reset()  # the page sees the reset and sets its dial there
    assert page.alpha == 0.5
    page.alpha = 0.55  # one press of ]: the dial counts from 0.5
    assert wait_until(lambda: service.loop.alpha == 0.55, 5.0)
    service.stop_trial("aborted")
    ends.wait(second)
    page.close()

    rows = samples_of(store_of(service), second)
    assert rows[0].tick == 0 and rows[0].alpha == 0.5
    assert {r.alpha for r in rows} == {0.5, 0.55}
    assert not any(r.before_start for r in rows)  # started at once: nothing before the start
    trial = store_of(service).get_trial(second)
    assert trial is not None and trial["alpha_initial"] == 0.5


def test_an_absolute_dial_must_be_brought_to_the_start_or_overridden(open_service):
    service, ends = open_service()
    page = Page(service, absolute=True)
    page.alpha = 0.8
    assert wait_until(lambda: service.hub.dial_status().reading == 0.8, 5.0)
    service.arm(DIAL)
    problem = service.snapshot()["armed"]["start_problem"]
    assert problem is not None and "50 %" in problem and "80 %" in problem
    with pytest.raises(DialNotAtStartError, match="set the dial to 50 %"):
        service.start_trial(DIAL)
    assert store_of(service).list_trials() == []  # a refused start leaves no trial behind
    time.sleep(0.2)
    assert service.loop.alpha == 0.8  # the knob is alpha, live while armed

    page.alpha = 0.5 + DIAL_START_TOLERANCE + 0.01
    assert wait_until(lambda: service.hub.dial_status().reading == page.alpha, 5.0)
    with pytest.raises(DialNotAtStartError):
        service.start_trial(DIAL)
    page.alpha = 0.5 + DIAL_START_TOLERANCE - 0.005
    assert wait_until(lambda: service.snapshot()["armed"]["start_problem"] is None, 5.0)
    inside = service.start_trial(DIAL)
    service.stop_trial("aborted")
    ends.wait(inside)

    page.alpha = 0.8
    assert wait_until(lambda: service.hub.dial_status().reading == 0.8, 5.0)
    overridden = service.start_trial(DIAL, override_dial=True)
    service.stop_trial("aborted")
    ends.wait(overridden)
    page.close()
    starts = {
        e["trial_id"]: e["detail"]
        for e in store_of(service).list_events()
        if e["kind"] == "trial_start"
    }
    assert starts[inside]["dial"] == {
        "absolute": True,
        "reading": pytest.approx(0.52),
        "overridden": False,
    }
    assert starts[overridden]["dial"] == {"absolute": True, "reading": 0.8, "overridden": True}


def test_dial_turns_before_the_start_are_recorded_and_marked(open_service):
    service, ends = open_service()
    page = Page(service)
    service.arm(DIAL)
    page.apply_reset()
    p_armed = np.array(service.snapshot()["p_tcp"])
    for alpha in (0.6, 0.7):  # the participant turns the dial before moving
        page.alpha = alpha
        assert wait_until(lambda a=alpha: service.loop.alpha == a, 5.0)
        time.sleep(0.1)
    assert service.snapshot()["alpha"] == 0.7  # what the participant's display shows
    trial_id = service.start_trial(DIAL)
    time.sleep(0.2)
    service.stop_trial("aborted")
    ends.wait(trial_id)
    page.close()

    store = store_of(service)
    rows = samples_of(store, trial_id)
    before = [r for r in rows if r.before_start]
    proper = [r for r in rows if not r.before_start]
    assert before and proper
    assert [r.tick for r in before] == list(range(-len(before), 0))
    assert [r.tick for r in proper] == list(range(len(proper)))
    assert {0.6, 0.7} <= {r.alpha for r in before}
    assert max(r.t_s for r in before) < min(r.t_s for r in proper)
    # The arm held still while armed.
    p_before = np.array([[r.p_tcp_x, r.p_tcp_y, r.p_tcp_z] for r in before])
    assert np.abs(p_before - p_armed).max() < 1e-3
    events = store.list_events(trial_id)
    early = [e for e in events if e["kind"] == "alpha_change" and e["detail"].get("before_start")]
    assert [(e["detail"]["from"], e["detail"]["to"]) for e in early] == [(0.5, 0.6), (0.6, 0.7)]
    kinds = [e["kind"] for e in events]
    assert kinds.index("trial_start") > max(i for i, e in enumerate(events) if e in early)
    # The trial's metrics are of the trial proper.
    trial = store.get_trial(trial_id)
    assert trial is not None
    assert trial["samples_count"] == len(proper)
    assert trial["duration_s"] == pytest.approx(proper[-1].t_s - proper[0].t_s)
    assert trial["alpha_mean"] == pytest.approx(0.7)
