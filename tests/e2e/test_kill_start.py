"""A start cut by SIGKILL: the trial's row and the session's transition are both or neither.

The server is killed inside the start's window at a named crash point
(``backend.crash_points``): once with the trial's row and the session's move to
``running`` written but not committed, once just after they committed. After a
restart the session either still waits for attempt 1 (nothing was stored) or
found attempt 1 interrupted; either way ``trials.csv`` holds one row per attempt.
"""

from __future__ import annotations

import csv
import signal
import sqlite3
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.crash_points import CRASH_AT_ENV, START_TRIAL_COMMITTED, START_TRIAL_UNCOMMITTED
from backend.export import export_store
from backend.storage.store import DatabaseTrialStore
from tests.e2e.conftest import start_server

SEED = 20240611


def _ok(res: httpx.Response, status: int = 200) -> Any:
    assert res.status_code == status, f"{res.request.method} {res.request.url}: {res.text}"
    return res.json()


def _act(api: httpx.Client, sid: int, action: str, **extra: Any) -> httpx.Response:
    return api.post(f"/api/sessions/{sid}/actions", json={"action": action, **extra})


def _to_first_trial_step(api: httpx.Client) -> tuple[int, dict[str, Any]]:
    participant = _ok(api.post("/api/participants", json={"code": "K01", "seed": SEED}), 201)
    sid = _ok(api.post("/api/sessions", json={"participant_id": participant["id"]}), 201)["id"]
    view = _ok(api.get(f"/api/sessions/{sid}"))
    for _ in range(80):
        if view["step"]["kind"] == "trial":
            return sid, view
        view = _ok(_act(api, sid, "skip", reason="test: go to the first trial"))
    raise AssertionError("no trial step in the plan")


def _start(api: httpx.Client, sid: int) -> httpx.Response:
    return _act(api, sid, "start_trial", override_dial=True, reason="test: the dial is not used")


def _session_trials(data: Path, sid: int) -> list[tuple[int, str, int, str]]:
    db = sqlite3.connect(data / "soalab.db")
    try:
        return db.execute(
            "select id, step, attempt, status from trials where session_id = ? order by id",
            (sid,),
        ).fetchall()
    finally:
        db.close()


@pytest.mark.parametrize("point", [START_TRIAL_UNCOMMITTED, START_TRIAL_COMMITTED])
def test_a_start_killed_in_its_window_stores_both_or_neither(tmp_path: Path, point: str):
    data = tmp_path / "data"
    server = start_server(data, tmp_path / "server.log", env={CRASH_AT_ENV: point})
    try:
        with server.api() as api:
            sid, view = _to_first_trial_step(api)
            step_id = view["step"]["id"]
            assert view["stage"] == "ready" and view["attempt"] == 1
            with pytest.raises(httpx.TransportError):  # killed before it could answer
                _start(api, sid)
        assert server.proc.wait(20) == -signal.SIGKILL
    finally:
        if server.proc.poll() is None:
            server.proc.kill()
        server.close_log()

    cut = _session_trials(data, sid)
    restarted = start_server(data, tmp_path / "server2.log")
    try:
        with restarted.api() as api:
            view = _ok(api.get(f"/api/sessions/{sid}"))
            if point == START_TRIAL_UNCOMMITTED:
                assert cut == []  # neither the trial's row ...
                assert view["stage"] == "ready"  # ... nor the session's move
                assert view["attempt"] == 1 and view["trial_id"] is None
            else:
                assert [(step, attempt) for _, step, attempt, _ in cut] == [(step_id, 1)]
                # Both: the session recorded the trial, found interrupted at the restart.
                trial_id = cut[0][0]
                assert _session_trials(data, sid) == [(trial_id, step_id, 1, "interrupted")]
                assert (view["stage"], view["trial_id"]) == ("interrupted", trial_id)
                view = _ok(_act(api, sid, "rerun", reason="test: the start was cut"))
                assert view["attempt"] == 2
            assert view["step"]["id"] == step_id
            started = _ok(_start(api, sid))
            assert started["stage"] == "running"
            _ok(_act(api, sid, "stop_trial"))
            deadline = time.monotonic() + 20
            while _ok(api.get(f"/api/sessions/{sid}"))["stage"] == "running":
                assert time.monotonic() < deadline, "the stopped trial never ended"
                time.sleep(0.1)
    finally:
        assert restarted.stop() == 0, restarted.log()

    store = DatabaseTrialStore.open(f"sqlite:///{data / 'soalab.db'}", writer=False)
    try:
        export_store(store, tmp_path / "export", files=["trials.csv"])
    finally:
        store.close()
    with (tmp_path / "export" / "trials.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["session_id"] == str(sid)]
    attempts = [(r["step"], r["attempt"]) for r in rows]
    assert len(attempts) == len(set(attempts)), f"two rows for one attempt: {attempts}"
    expected = 1 if point == START_TRIAL_UNCOMMITTED else 2
    assert sorted(int(a) for _, a in attempts) == list(range(1, expected + 1))
