"""`soalab serve --robot gen3-emulator`: a trial through the HTTP API on the Kortex driver."""

from __future__ import annotations

import json
import sqlite3
import threading
import time

import websockets.sync.client
from playwright.sync_api import Browser, expect

from backend.control.service import wait_until
from tests.e2e.conftest import start_server


def test_a_trial_runs_on_the_gen3_driver_and_an_e_stop_needs_the_explicit_clear(
    tmp_path, browser: Browser
):
    data = tmp_path / "data"
    server = start_server(data, tmp_path / "server.log", env={"SOALAB_ROBOT": "gen3-emulator"})
    stop_driving = threading.Event()
    try:
        with server.api() as api:
            health = api.get("/api/health").json()
            assert health["robot"] == "gen3-emulator"
            p0 = api.get("/api/state").json()["p_tcp"]
            res = api.post("/api/trials", json={"task": "cylinder", "goal": "far"})
            assert res.status_code == 201, res.text
            trial_id = res.json()["id"]
            ws_url = server.base_url.replace("http", "ws") + "/ws/input?name=gen3-test"

            def drive() -> None:
                msg = {"type": "input", "x": 0.0, "y": 0.6, "twist": 0.0, "grasp": False}
                msg["alpha"] = 0.0  # the participant alone
                with websockets.sync.client.connect(ws_url) as ws:
                    while not stop_driving.is_set():
                        ws.send(json.dumps(msg))
                        time.sleep(0.02)

            driver = threading.Thread(target=drive, daemon=True)
            driver.start()

            def moved() -> float:
                p = api.get("/api/state").json()["p_tcp"]
                return max(abs(a - b) for a, b in zip(p, p0, strict=True))

            assert wait_until(lambda: moved() > 0.02, 15.0, poll_s=0.1), server.log()
            stop_driving.set()
            driver.join(5)
            assert api.post("/api/trials/current/stop").status_code == 200

            # E-STOP in the panel: the arm's own e-stop latches; a trial needs the clear.
            page = browser.new_page()
            page.goto(server.base_url + "/")
            expect(page.get_by_test_id("state")).to_have_text("idle", timeout=20_000)
            expect(page.get_by_test_id("clear-faults")).to_be_hidden()
            page.get_by_test_id("estop").click()
            expect(page.get_by_test_id("live-robot")).to_contain_text(
                "emergency stop", timeout=10_000
            )
            expect(page.get_by_test_id("live-robot")).to_contain_text("Clear robot faults")
            assert "emergency stop" in api.get("/api/state").json()["robot_fault"]
            page.get_by_role("button", name="Release e-stop").click()
            expect(page.get_by_test_id("state")).to_have_text("idle", timeout=10_000)
            refused = api.post("/api/trials", json={"task": "cylinder", "goal": "far"})
            assert refused.status_code == 409 and "fault" in refused.text
            page.get_by_test_id("clear-faults").click()
            expect(page.get_by_test_id("clear-faults")).to_be_hidden(timeout=10_000)
            assert api.get("/api/state").json()["robot_fault"] is None
            page.close()
            again = api.post("/api/trials", json={"task": "cylinder", "goal": "far"})
            assert again.status_code == 201, again.text
            assert api.post("/api/trials/current/stop").status_code == 200
    finally:
        stop_driving.set()
        code = server.stop()
    assert code == 0, server.log()

    db = sqlite3.connect(data / "soalab.db")
    robot, rate, status = db.execute(
        "select robot, control_rate_hz, status from trials where id = ?", (trial_id,)
    ).fetchone()
    samples = db.execute("select count(*) from samples where trial_id = ?", (trial_id,)).fetchone()
    kinds = [k for (k,) in db.execute("select kind from events order by id")]
    db.close()
    assert (robot, rate, status) == ("gen3-emulator", 40.0, "aborted")
    assert samples[0] >= 10  # 40 Hz ticks, recorded
    assert "robot_fault" in kinds and "robot_faults_cleared" in kinds
