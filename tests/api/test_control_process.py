"""The control loop in a process of its own: the service as ``soalab serve`` runs it.

The app runs here (the test's process is the web side); the loop, the twin
and the 3D views run in the control process it starts.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from backend.bench_stress import MachineBaseline
from backend.control.process import HUNG_AFTER_S, _Child
from backend.main import create_app
from backend.runtime import Runtime
from backend.vocabulary import EventKind
from tests.api.conftest import make_settings

#: Slack over the machine's own wake-up misses in the same window: the loop and the probe
#: are two threads on a 2-core machine shared with other work, not one.
MISSED_SLACK = 10


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = make_settings(tmp_path_factory.mktemp("soalab-data"), control_process=True)
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        yield c


def _runtime(client: TestClient) -> Runtime:
    rt: Runtime = client.app.state.runtime  # type: ignore[attr-defined]
    return rt


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _start(client: TestClient) -> int:
    r = client.post("/api/trials", json={"task": "cylinder", "goal": "far"})
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _stop_if_running(client: TestClient) -> None:
    if client.get("/api/state").json()["state"] == "running":
        client.post("/api/trials/current/stop", json={"status": "aborted"})


def test_the_loop_runs_in_another_process(client: TestClient) -> None:
    state = client.get("/api/state").json()
    pid = state["control_process"]["pid"]
    assert pid is not None and pid != os.getpid()
    assert state["loop_running"] is True
    health = client.get("/api/health").json()
    assert health["loop_running"] is True and health["loop_hz"] > 100
    trial_id = _start(client)
    _wait(lambda: client.get("/api/state").json()["state"] == "running", 5, "the trial")
    time.sleep(0.5)
    client.post("/api/trials/current/stop", json={"status": "ok"}).raise_for_status()
    _wait(lambda: client.get(f"/api/trials/{trial_id}").json()["status"] == "ok", 10, "the close")
    row = client.get(f"/api/trials/{trial_id}").json()
    assert row["samples_count"] > 100  # the child's samples were stored here
    stats = client.get("/api/loop-stats").json()
    assert stats["view"]["participant_port"] == health["viser_port"]


def _window(client: TestClient, seconds: float, work: Any) -> tuple[dict[str, Any], int]:
    """The loop's figures and the machine's wake-up misses over ``seconds`` of ``work()``."""
    client.post("/api/loop-stats/reset").raise_for_status()
    baseline = MachineBaseline(seconds).start()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        work()
    machine = baseline.result()
    return client.get("/api/loop-stats").json()["loop"], int(machine["missed_wakeups"])


def test_a_heavy_parse_on_the_web_side_costs_the_loop_no_ticks(client: TestClient) -> None:
    # 80 MB of JSON parsed here holds this process's GIL for a second or more: in one
    # process with the loop, that is nearly every tick missed (it ran 35 of 1,250).
    big = "[" + "1," * 40_000_000 + "1]"
    quiet, quiet_machine = _window(client, 2.5, lambda: time.sleep(0.05))
    loaded, machine = _window(client, 2.5, lambda: json.loads(big))
    # And the body through the service's door (refused at 413, unread).
    refused = client.post(
        "/api/trials", content=big.encode(), headers={"Content-Type": "application/json"}
    )
    assert refused.status_code == 413
    missed = loaded["missed_ticks_since_reset"]
    busy = missed - loaded["missed_ticks_waiting_since_reset"]
    assert loaded["ticks_since_reset"] > 1000
    assert busy == 0, loaded
    # The rule: no more than the same time without the load, plus what the
    # machine itself missed meanwhile.
    allowed = quiet["missed_ticks_since_reset"] + machine + MISSED_SLACK
    assert missed <= allowed, (loaded, quiet, machine, quiet_machine)


def test_estop_crosses_the_boundary_within_a_tick(client: TestClient) -> None:
    rt = _runtime(client)
    trial_id = _start(client)
    time.sleep(0.3)
    t_request = rt.service.clock.now()
    r = client.post("/api/estop")
    assert r.status_code == 200, r.text
    assert client.get("/api/state").json()["state"] == "estop"
    _wait(lambda: client.get(f"/api/trials/{trial_id}").json()["status"] != "running", 10, "close")
    assert client.get(f"/api/trials/{trial_id}").json()["status"] == "aborted"
    rt.store.flush(5.0)
    events = [e for e in rt.store.list_events(trial_id) if e["kind"] == EventKind.ESTOP]
    assert len(events) == 1
    # Applied by the control thread before a tick: within a few periods of the request
    # leaving this thread (the pipe and two thread wake-ups on a loaded machine).
    assert events[0]["t"] - t_request < 0.05, (events[0]["t"], t_request)
    client.post("/api/estop/release").raise_for_status()
    assert client.get("/api/state").json()["state"] == "idle"


def _check_replaced(client: TestClient, trial_id: int, before: dict[str, Any], reason: str) -> None:
    """The cut trial's state and fault name ``reason``; a new process takes over, trials run."""
    rt = _runtime(client)
    state = client.get("/api/state").json()
    assert state["trial"] is None
    assert reason in (state["control_process"]["last_exit"] or "")
    rt.store.flush(5.0)
    faults = [e for e in rt.store.list_events(trial_id) if e["kind"] == EventKind.ROBOT_FAULT]
    assert faults and reason in json.dumps(faults[-1]["detail"])
    _wait(
        lambda: (
            client.get("/api/state").json()["control_process"]["starts"] == before["starts"] + 1
            and client.get("/api/state").json()["loop_running"]
        ),
        90,
        "a new control process",
    )
    after = client.get("/api/state").json()["control_process"]
    assert after["pid"] != before["pid"]
    health = client.get("/api/health").json()
    assert health["viser_port"] == rt.viser_port
    second = _start(client)
    time.sleep(0.3)
    client.post("/api/trials/current/stop", json={"status": "ok"}).raise_for_status()
    _wait(lambda: client.get(f"/api/trials/{second}").json()["status"] == "ok", 10, "close")


def test_a_killed_control_process_interrupts_the_trial_and_is_replaced(
    client: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    _stop_if_running(client)
    trial_id = _start(client)
    time.sleep(0.5)
    before = client.get("/api/state").json()["control_process"]
    os.kill(before["pid"], signal.SIGKILL)
    killed_at = time.monotonic()
    _wait(
        lambda: client.get(f"/api/trials/{trial_id}").json()["status"] == "interrupted",
        10,
        "the trial closed as interrupted",
    )
    # A new control process takes over, and trials run again.
    _check_replaced(client, trial_id, before, "control process stopped")
    # The dead one is not watched any more: no hang is reported for it afterwards.
    time.sleep(max(0.0, killed_at + HUNG_AFTER_S + 1.0 - time.monotonic()))
    assert not [r for r in caplog.records if "hung" in r.getMessage()]


def test_a_hung_control_process_is_killed_interrupts_the_trial_and_is_replaced(
    client: TestClient,
) -> None:
    _stop_if_running(client)
    trial_id = _start(client)
    time.sleep(0.5)
    before = client.get("/api/state").json()["control_process"]
    # Alive, but neither ticking nor answering: as a loop stuck in a driver call looks.
    os.kill(before["pid"], signal.SIGSTOP)
    stopped_at = time.monotonic()
    try:
        _wait(
            lambda: client.get(f"/api/trials/{trial_id}").json()["status"] == "interrupted",
            HUNG_AFTER_S + 15,
            "the hung process's trial closed as interrupted",
        )
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(before["pid"], signal.SIGCONT)  # the watch failed: let it go on
    # Not before the watch's bound: a pause shorter than it is no hang.
    assert time.monotonic() - stopped_at >= HUNG_AFTER_S
    _check_replaced(client, trial_id, before, "hung")


def test_trial_end_listeners_hear_of_every_trial(client: TestClient) -> None:
    rt = _runtime(client)
    heard: list[tuple[int, str]] = []
    done = threading.Event()

    def listener(trial_id: int, status: str, _success: bool | None) -> None:
        heard.append((trial_id, status))
        done.set()

    rt.service.add_trial_end_listener(listener)
    _stop_if_running(client)
    trial_id = _start(client)
    client.post("/api/trials/current/stop", json={"status": "aborted"}).raise_for_status()
    assert done.wait(10.0)
    assert (trial_id, "aborted") in heard


def test_a_refused_call_is_refused_and_the_control_process_keeps_running(
    client: TestClient,
) -> None:
    _stop_if_running(client)
    pid = client.get("/api/state").json()["control_process"]["pid"]
    # The trial state machine's own error (not picklable as is) crosses as a ServiceError.
    refused = client.post("/api/trials/current/stop", json={"status": "aborted"})
    assert refused.status_code == 409, refused.text
    trial_id = _start(client)
    client.post("/api/trials/current/stop", json={"status": "aborted"}).raise_for_status()
    assert client.get(f"/api/trials/{trial_id}").json()["id"] == trial_id
    assert client.get("/api/state").json()["control_process"]["pid"] == pid


def test_a_study_trial_is_recorded_with_its_step_and_a_killed_loop_interrupts_it(
    client: TestClient,
) -> None:
    from tests.api.test_study_api import act, new_session, ok, skip_to, view  # noqa: PLC0415

    _stop_if_running(client)
    sid = new_session(client)["id"]
    skip_to(client, sid, "perception/round-2/trial-1")
    running = ok(act(client, sid, "start_trial"))
    assert running["stage"] == "running"
    trial_id = running["trial_id"]
    # The study's own writes committed with the trial's row, across the boundary.
    row = client.get(f"/api/trials/{trial_id}").json()
    assert (row["session_id"], row["step"], row["attempt"]) == (
        sid,
        "perception/round-2/trial-1",
        1,
    )
    assert client.get("/api/state").json()["alpha_blinded"] is True
    before = client.get("/api/state").json()["control_process"]
    os.kill(before["pid"], signal.SIGKILL)
    _wait(lambda: view(client, sid)["stage"] == "interrupted", 15, "the session interrupted")
    assert client.get(f"/api/trials/{trial_id}").json()["status"] == "interrupted"
    _wait(
        lambda: (
            client.get("/api/state").json()["control_process"]["starts"] == before["starts"] + 1
        ),
        90,
        "a new control process",
    )
    rerun = ok(act(client, sid, "rerun", reason="the control process was restarted"))
    assert (rerun["stage"], rerun["attempt"]) == ("ready", 2)


def test_the_watch_sees_a_loop_that_stopped_ticking_while_its_process_still_talks() -> None:
    # A loop stuck in a driver call, its process still sending the live state: the same
    # loop time again and again is no progress; a newer one, or a loop that says it is not
    # running (it died: the service reports that itself), is.
    child = _Child(None, None)  # type: ignore[arg-type]
    child.progress({"loop_running": True, "t": 1.0})
    seen = child.ticked_at
    time.sleep(0.01)
    child.progress({"loop_running": True, "t": 1.0})
    assert child.ticked_at == seen
    child.progress({"loop_running": True, "t": 1.002})
    assert child.ticked_at > seen
    seen = child.ticked_at
    time.sleep(0.01)
    child.progress({"loop_running": False, "t": 1.002})
    assert child.ticked_at > seen
