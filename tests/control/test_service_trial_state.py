"""The control service's shape: its trial state, an injected input hub, the blinding switch.

On the twin and a real database (SQLite and PostgreSQL, as ``test_service``).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy import select

from backend.control.loop import RealTimeClock
from backend.control.service import ControlService, ServiceError, TrialSpec, wait_until
from backend.control.trial_state import TrialState
from backend.inputs.hub import InputHub
from backend.robots.twin import TwinRobot
from backend.storage.models import Event
from backend.storage.store import DatabaseTrialStore
from tests.storage.conftest import db_url, pg_schema, pg_url

__all__ = ["db_url", "pg_schema", "pg_url"]

SPEC = TrialSpec("cylinder", "far", "fixed", 0.3)


@pytest.fixture
def store(db_url: str) -> Iterator[DatabaseTrialStore]:
    store = DatabaseTrialStore.open(db_url)
    try:
        yield store
    finally:
        store.close()


@pytest.fixture
def hub_and_service(store: DatabaseTrialStore) -> Iterator[tuple[InputHub, ControlService]]:
    clock = RealTimeClock(spin_s=0.0)
    hub = InputHub(clock.now)
    service = ControlService(TwinRobot(control_rate_hz=500.0), store, clock=clock, hub=hub)
    service.start()
    try:
        yield hub, service
    finally:
        service.shutdown()


def lease_events(store: DatabaseTrialStore) -> list[dict]:
    with store.engine.connect() as conn:
        rows = conn.execute(select(Event.detail).where(Event.kind == "lease_change")).all()
    return [r[0] for r in rows]


def test_the_injected_hub_is_the_one_driven_and_its_lease_changes_are_recorded(
    hub_and_service, store
):
    hub, service = hub_and_service
    assert service.hub is hub
    hub.connect("page")
    assert service.snapshot()["driver"] == "page"
    assert wait_until(lambda: lease_events(store), 10.0)
    assert lease_events(store)[0] == {"from": None, "to": "page", "reason": "connected"}


def test_an_armed_trial_waits_under_the_e_stop_and_a_start_is_refused_there(hub_and_service):
    _, service = hub_and_service
    assert service.trial_state is TrialState.IDLE
    service.arm(SPEC)
    assert service.trial_state is TrialState.ARMED
    service.estop()
    assert service.trial_state is TrialState.ESTOP
    assert service.snapshot()["state"] == "estop"
    assert service.snapshot()["armed"] is not None  # still armed, under the e-stop
    with pytest.raises(ServiceError, match="emergency stop"):
        service.start_trial(SPEC)
    assert service.trial_state is TrialState.ESTOP and service.current_trial_id is None
    service.release_estop()
    assert service.trial_state is TrialState.ARMED
    trial_id = service.start_trial(SPEC)
    assert service.trial_state is TrialState.RUNNING
    with pytest.raises(ServiceError, match=f"trial {trial_id} is running; it cannot be armed"):
        service.arm(TrialSpec("cylinder", "near"))
    assert service.current_trial_id == trial_id  # nothing changed
    service.estop()  # the running trial ends as aborted, then the e-stop holds
    assert service.trial_state is TrialState.ESTOP and service.current_trial_id is None
    service.release_estop()
    assert service.trial_state is TrialState.IDLE
    with pytest.raises(ServiceError, match="no trial is running"):
        service.stop_trial()


def test_blinding_is_switched_by_its_method_and_hides_alpha_from_the_live_state(
    hub_and_service,
):
    _, service = hub_and_service
    service.start_trial(SPEC)
    assert wait_until(lambda: service.snapshot()["alpha"] == 0.3, 10.0)
    service.set_blind(True)
    live = service.snapshot()
    assert service.blind and live["alpha_blinded"]
    assert live["alpha"] is None and live["a_out"] is None
    with pytest.raises(ServiceError, match="true or false"):
        service.set_blind("yes")  # type: ignore[arg-type]
    assert service.blind  # nothing changed
    service.set_blind(False)
    assert service.snapshot()["alpha"] == 0.3
    with pytest.raises(AttributeError):
        service.blind = True  # type: ignore[misc]  # read-only: set_blind is the way
