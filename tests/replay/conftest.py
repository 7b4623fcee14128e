"""Replay fixtures: real twin trials recorded by the control service into a study database.

Once per test session: a ``--data-dir`` with the SQLite database the service
writes, two trials run by the scripted participant on the twin (rehearsal, at the
highest rehearsal speed: the samples are what the service's loop and writer
record in a live trial),
and that database exported as CSV and as Parquet.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import pytest

from backend.control.loop import RealTimeClock
from backend.control.service import ControlService, TrialSpec
from backend.export import export_store
from backend.robots.twin import TwinRobot
from backend.storage.store import DatabaseTrialStore
from tests.control.test_service import TRIAL_TIMEOUT_S, max_rehearsal_speed


@dataclass(frozen=True)
class RecordedStudy:
    """Where the recorded trials are: the data dir, its database URL, the two exports."""

    data_dir: Path
    url: str
    csv_export: Path
    parquet_export: Path
    #: The trials' ids, in the order run: (cylinder/near dial 0.5, cylinder/far fixed 0.8).
    trial_ids: tuple[int, int]


@pytest.fixture(scope="session")
def recorded_study(tmp_path_factory: pytest.TempPathFactory) -> RecordedStudy:
    root = tmp_path_factory.mktemp("replay")
    data_dir = root / "data"
    data_dir.mkdir()
    url = f"sqlite:///{(data_dir / 'soalab.db').resolve()}"
    store = DatabaseTrialStore.open(url)
    service = ControlService(
        TwinRobot(control_rate_hz=500.0),
        store,
        clock=RealTimeClock(speed=max_rehearsal_speed(), spin_s=0.0),
        rehearsal=True,
    )
    ended: dict[int, str] = {}
    cond = threading.Condition()

    def on_end(trial_id: int, status: str, grasp_success: bool | None) -> None:
        with cond:
            ended[trial_id] = status
            cond.notify_all()

    service.add_trial_end_listener(on_end)
    service.start()
    ids = []
    try:
        for spec in (
            TrialSpec("cylinder", "near", "dial", 0.5),
            TrialSpec("cylinder", "far", "fixed", 0.8),
        ):
            trial_id = service.start_trial(spec)
            with cond:
                assert cond.wait_for(lambda tid=trial_id: tid in ended, TRIAL_TIMEOUT_S)
            assert ended[trial_id] == "ok"
            ids.append(trial_id)
        csv_dir, parquet_dir = root / "export-csv", root / "export-parquet"
        export_store(store, csv_dir, fmt="csv")
        export_store(store, parquet_dir, fmt="parquet")
    finally:
        try:
            service.shutdown()
        finally:
            store.close()
    return RecordedStudy(data_dir, url, csv_dir, parquet_dir, (ids[0], ids[1]))
