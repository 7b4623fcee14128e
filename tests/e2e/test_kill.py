"""SIGKILL during a recorded trial loses nothing older than the writer's batch window."""

from __future__ import annotations

import json
import signal
import sqlite3
import threading
import time

import websockets.exceptions
import websockets.sync.client

from tests.e2e.conftest import start_server

#: The writer commits at least every 50 ms; a sample is committed at most 100 ms after
#: it was taken. Allow the same again for the kill itself.
WINDOW_S = 0.1 + 0.1


def test_sigkill_mid_trial_keeps_every_sample_older_than_the_batch_window(tmp_path):
    data = tmp_path / "data"
    server = start_server(data, tmp_path / "server.log")
    stop_driving = threading.Event()
    try:
        with server.api() as api:
            res = api.post("/api/trials", json={"task": "cylinder", "goal": "far"})
            assert res.status_code == 201, res.text
            trial_id = res.json()["id"]
            ws_url = server.base_url.replace("http", "ws") + "/ws/input?name=kill-test"

            def drive() -> None:
                msg = {
                    "type": "input",
                    "x": 0.3,
                    "y": 0.5,
                    "twist": -0.2,
                    "grasp": False,
                    "alpha": 0.5,
                }
                try:
                    with websockets.sync.client.connect(ws_url) as ws:
                        while not stop_driving.is_set():
                            ws.send(json.dumps(msg))
                            time.sleep(0.016)
                except (OSError, websockets.exceptions.ConnectionClosed):
                    pass  # the server was killed under us: that is the test

            driver = threading.Thread(target=drive, daemon=True)
            driver.start()
            time.sleep(2.0)
            last_t = api.get("/api/state").json()["t"]
            start_t = last_t - 2.0
        server.proc.send_signal(signal.SIGKILL)
        server.proc.wait(10)
    finally:
        stop_driving.set()
        if server.proc.poll() is None:
            server.proc.kill()
        server.close_log()

    db = sqlite3.connect(data / "soalab.db")
    ticks, max_t = db.execute(
        "select count(*), max(t) from samples where trial_id = ?", (trial_id,)
    ).fetchone()
    gaps = db.execute(
        "select count(*) from samples where trial_id = ? and tick >= ?", (trial_id, ticks)
    ).fetchone()[0]
    db.close()
    assert gaps == 0, "ticks are not contiguous from 0"
    assert max_t >= last_t - WINDOW_S, (
        f"samples up to t={max_t:.3f} s survived; the state showed t={last_t:.3f} s before "
        f"the kill (window {WINDOW_S} s); trial began near t={start_t:.3f} s"
    )

    restarted = start_server(data, tmp_path / "server2.log")
    try:
        with restarted.api() as api:
            trial = api.get(f"/api/trials/{trial_id}").json()
        assert trial["status"] == "interrupted"
        assert trial["samples_count"] == ticks
        assert trial["path_length_m"] > 0.01
    finally:
        assert restarted.stop() == 0


def test_sigterm_closes_the_running_trial_as_interrupted_and_flushes(tmp_path):
    data = tmp_path / "data"
    server = start_server(data, tmp_path / "server.log")
    with server.api() as api:
        trial_id = api.post("/api/trials", json={"task": "golf_ball", "goal": "far"}).json()["id"]
        time.sleep(1.0)
    assert server.stop(signal.SIGTERM) == 0, server.log()
    assert "SoA Lab stopped" in server.log()
    db = sqlite3.connect(data / "soalab.db")
    status, samples_count, ended_at = db.execute(
        "select status, samples_count, ended_at from trials where id = ?", (trial_id,)
    ).fetchone()
    (stored,) = db.execute(
        "select count(*) from samples where trial_id = ?", (trial_id,)
    ).fetchone()
    kinds = [k for (k,) in db.execute("select kind from events where trial_id = ?", (trial_id,))]
    db.close()
    assert status == "interrupted"
    assert ended_at is not None
    assert samples_count == stored > 300
    assert kinds[0] == "trial_start"
    assert kinds[-1] == "trial_end"
