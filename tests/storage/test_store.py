"""DatabaseTrialStore: what the control service and the API use, end to end."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from backend.export import export_store
from backend.export.codebook import CODEBOOK
from backend.storage.store import DatabaseTrialStore, StorageError
from backend.storage.writer import WriterClosedError
from tests.storage._helpers import make_sample


@dataclass(frozen=True)
class Spec:
    task: str = "cylinder"
    goal: str = "far"
    alpha_mode: str = "dial"
    alpha: float = 0.4


def test_a_trial_through_the_store(db_url, tmp_path):
    store = DatabaseTrialStore.open(db_url, commit_interval_s=0.02)
    try:
        trial_id = store.create_trial(Spec(), robot="twin", rate_hz=500.0, settings={"v": 1})
        rec = store.recorder_for(trial_id)
        store.add_event("trial_start", trial_id=trial_id, t=0.0, detail={"task": "cylinder"})
        for i in range(250):
            rec.append(make_sample(i, alpha=0.4 if i < 100 else 0.6, theta_d=math.nan))
        store.add_event("trial_end", trial_id=trial_id, t=0.5, detail={"status": "ok"})
        store.finish_trial(trial_id, "ok", True)  # flushes first
        trial = store.get_trial(trial_id)
        assert trial is not None
        assert (trial["status"], trial["grasp_success"], trial["samples_count"]) == (
            "ok",
            True,
            250,
        )
        assert (trial["alpha_changes"], trial["theta_d_mean_rad"]) == (1, None)
        assert trial["alpha_initial"] == 0.4 and trial["settings"] == {"v": 1}
        assert [t["id"] for t in store.list_trials(5)] == [trial_id]
        store.add_event("button", trial_id=trial_id, t=0.6, detail={"pressed": True})
        assert store.flush()
        kinds = [(e["kind"], e["trial_id"]) for e in store.list_events(limit=10)]
        assert kinds == [("trial_start", trial_id), ("trial_end", trial_id), ("button", trial_id)]
        assert store.list_events(trial_id + 1) == []
        assert store.get_trial(trial_id + 1) is None
        counts = export_store(store, tmp_path / "export")
        assert counts == {
            "participants.csv": 0,
            "sessions.csv": 0,
            "trials.csv": 1,
            "survey_responses.csv": 0,
            "perception.csv": 0,
            "events.csv": 3,
            "samples.csv": 250,
            "codebook.csv": len(CODEBOOK),
        }  # the codebook: one row per exported column
        assert store.label.startswith(store.engine.dialect.name)
    finally:
        assert store.close()
    with pytest.raises(WriterClosedError):
        rec.append(make_sample(250))


def test_reopening_after_a_crash_marks_the_running_trial_interrupted(db_url):
    store = DatabaseTrialStore.open(db_url)
    trial_id = store.create_trial(
        Spec(alpha_mode="fixed"), robot="twin", rate_hz=500.0, settings={}
    )
    rec = store.recorder_for(trial_id)
    for i in range(20):
        rec.append(make_sample(i))
    assert store.close()  # the process "dies" here: the trial is never finished
    store = DatabaseTrialStore.open(db_url)
    try:
        trial = store.get_trial(trial_id)
        assert trial is not None
        assert (trial["status"], trial["samples_count"], trial["ended_at"]) == (
            "interrupted",
            20,
            None,
        )
    finally:
        store.close()


def test_a_reader_store_needs_a_migrated_database_and_writes_events_directly(db_url):
    with pytest.raises(StorageError, match="no SoA Lab tables"):
        DatabaseTrialStore.open(db_url, writer=False)
    DatabaseTrialStore.open(db_url).close()  # migrates
    reader = DatabaseTrialStore.open(db_url, writer=False)
    try:
        reader.add_event("estop", detail={"engaged": True})
        with pytest.raises(StorageError, match="without a writer"):
            reader.recorder_for(1)
        assert reader.repo.list_events()[0].kind == "estop"
    finally:
        assert reader.close()
