"""A study's dial trial: armed while it waits for its start, and the absolute knob's start.

On a real database (SQLite and PostgreSQL), the twin, and a driving page with
a throttle (``tests.control.test_service.Page``), with no scripted participant.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from backend.control.loop import RealTimeClock
from backend.control.service import ControlService, wait_until
from backend.robots.twin import TwinRobot
from backend.storage.store import DatabaseTrialStore
from backend.study.service import ConflictError, StudyService
from backend.study.store import StudyStore
from tests.control.test_service import Ends, Page
from tests.storage.conftest import db_url, pg_schema, pg_url

__all__ = ["db_url", "pg_schema", "pg_url"]

SEED = 20240611


@pytest.fixture
def rig(db_url: str) -> Iterator[tuple[StudyService, ControlService, Ends]]:
    store = DatabaseTrialStore.open(db_url)
    control = ControlService(TwinRobot(control_rate_hz=500.0), store, clock=RealTimeClock())
    ends = Ends()
    control.add_trial_end_listener(ends)
    study = StudyService(StudyStore(store.engine), control)
    control.start()
    try:
        yield study, control, ends
    finally:
        try:
            control.shutdown()
        finally:
            store.close()


def test_a_dial_trial_waits_for_the_knob_or_a_logged_override(rig):
    study, control, ends = rig
    page = Page(control, absolute=True)
    page.alpha = 0.8  # the throttle where the previous participant left it
    sid = int(study.start_session(study.enrol("P01", SEED)["id"])["id"])
    view = study.view(sid)
    while view["step"]["kind"] != "trial" or view["step"]["alpha_mode"] != "dial":
        view = study.act(sid, "skip", reason="not part of this test")
        if view["step"]["kind"] == "trial":
            # A trial step waiting for its start is armed: its dial is live.
            assert control.armed_spec is not None
            assert control.armed_spec.task == view["step"]["task"]
    assert control.armed_spec is not None and control.armed_spec.alpha_mode == "dial"
    assert wait_until(lambda: control.loop.alpha == 0.8, 5.0)  # the knob is alpha, live
    view = study.view(sid)
    assert "set the dial to 50 %" in view["dial_start_problem"]
    assert "80 %" in view["dial_start_problem"]

    with pytest.raises(ConflictError, match="set the dial to 50 %"):
        study.act(sid, "start_trial")
    with pytest.raises(ConflictError, match="reason"):
        study.act(sid, "start_trial", override_dial=True)
    assert study.view(sid)["stage"] == "ready"
    view = study.act(sid, "start_trial", override_dial=True, reason="the throttle sticks")
    assert view["stage"] == "running"
    trial_id = view["trial_id"]
    view = study.act(sid, "stop_trial")
    ends.wait(trial_id)
    page.close()
    deviations = [
        e["detail"]
        for e in study.store.events(sid, limit=100, kind="deviation")
        if e["detail"].get("deviation") == "dial_not_at_start"
    ]
    assert len(deviations) == 1
    assert deviations[0]["trial_id"] == trial_id
    assert deviations[0]["reason"] == "the throttle sticks"
    assert deviations[0]["dial_reading"] == 0.8
    assert deviations[0]["alpha_initial"] == 0.5
