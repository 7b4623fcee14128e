"""Every HTTP route, including the bad inputs, against the real running service."""

from __future__ import annotations

import gc
import io
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.control.service import wait_until


def state(client: TestClient) -> dict:
    res = client.get("/api/state")
    assert res.status_code == 200
    return res.json()


def ensure_idle(client: TestClient) -> None:
    client.post("/api/estop/release")
    if state(client)["trial"] is not None:
        assert client.post("/api/trials/current/stop").status_code == 200


def test_health_reports_robot_ports_and_rate(client: TestClient):
    assert wait_until(lambda: client.get("/api/health").json()["loop_hz"] is not None, 5.0)
    time.sleep(1.5)  # the first rate figure includes start-up
    body = client.get("/api/health").json()
    assert body["status"] == "ok"
    assert body["robot"] == "twin"
    assert body["loop_running"] is True
    assert isinstance(body["viser_port"], int)
    assert isinstance(body["viser_experimenter_port"], int)
    assert body["viser_port"] != body["viser_experimenter_port"]
    assert 400 < body["loop_hz"] < 600
    assert body["database"].startswith("sqlite")


def test_panel_is_served(client: TestClient):
    res = client.get("/", follow_redirects=True)
    assert res.status_code == 200
    assert "experimenter panel" in res.text
    assert client.get("/static/input.js").status_code == 200


def test_tasks_lists_every_goal(client: TestClient):
    body = client.get("/api/tasks").json()
    goals = {t["name"]: t["goals"] for t in body["tasks"]}
    assert goals["cylinder"] == ["near", "far"]
    assert goals["golf_ball"] == ["near", "far"]
    assert goals["tomato_paste"] == ["default"]
    assert body["experimental"] == ["cylinder", "golf_ball"]


def test_trial_lifecycle(client: TestClient):
    ensure_idle(client)
    res = client.post(
        "/api/trials",
        json={"task": "golf_ball", "goal": "near", "alpha_mode": "fixed", "alpha": 0.25},
    )
    assert res.status_code == 201, res.text
    trial_id = res.json()["id"]
    live = state(client)
    assert live["state"] == "running"
    assert live["trial"]["id"] == trial_id
    assert live["alpha"] == 0.25
    again = client.post("/api/trials", json={"task": "cylinder", "goal": "far"})
    assert again.status_code == 409
    assert "still running" in again.json()["detail"]
    assert (
        client.post("/api/scene/reset", json={"task": "cylinder", "goal": "far"}).status_code == 409
    )
    time.sleep(0.3)
    res = client.post("/api/trials/current/stop", json={"status": "aborted"})
    assert res.status_code == 200
    assert res.json() == {"id": trial_id, "status": "aborted"}
    assert client.post("/api/trials/current/stop").status_code == 409

    def closed() -> bool:
        return client.get(f"/api/trials/{trial_id}").json()["status"] == "aborted"

    assert wait_until(closed, 5.0)
    trial = client.get(f"/api/trials/{trial_id}").json()
    assert trial["task"] == "golf_ball"
    assert trial["goal"] == "near"
    assert trial["alpha_mode"] == "fixed"
    assert trial["alpha_initial"] == 0.25
    assert trial["samples_count"] > 50
    assert trial["alpha_mean"] == pytest.approx(0.25)
    listed = client.get("/api/trials", params={"limit": 5}).json()
    assert listed[0]["id"] == trial_id


@pytest.mark.parametrize(
    "body",
    [
        {"task": "cylinder", "goal": "far", "colour": "red"},  # unknown field
        {"task": "cylinder", "goal": "far", "alpha": 1.5},
        {"task": "cylinder", "goal": "far", "alpha": -0.1},
        {"task": "cylinder", "goal": "far", "alpha_mode": "sometimes"},
        {"task": "banana", "goal": "far"},
        {"task": "cylinder", "goal": "default"},
        {"task": "cylinder"},
    ],
)
def test_bad_trial_requests_are_refused_and_change_nothing(client: TestClient, body: dict):
    ensure_idle(client)
    before = client.get("/api/trials", params={"limit": 1}).json()
    res = client.post("/api/trials", json=body)
    assert res.status_code == 422, res.text
    assert state(client)["trial"] is None
    assert client.get("/api/trials", params={"limit": 1}).json() == before


def test_scene_reset(client: TestClient):
    ensure_idle(client)
    res = client.post("/api/scene/reset", json={"task": "tomato_paste", "goal": "default"})
    assert res.status_code == 200
    assert wait_until(lambda: state(client)["task"] == "tomato_paste", 2.0)
    assert (
        client.post("/api/scene/reset", json={"task": "tomato_paste", "goal": "far"}).status_code
        == 422
    )
    assert client.post("/api/scene/reset", json={"task": "cylinder"}).status_code == 422


def test_unknown_trial_is_404(client: TestClient):
    assert client.get("/api/trials/999999").status_code == 404
    assert client.get("/api/trials", params={"limit": 0}).status_code == 422


@pytest.mark.parametrize(
    ("path", "body", "where"),
    [
        ("/api/replay", '{"trials": NaN}', "trials"),
        ("/api/replay", '{"trials": [Infinity]}', "trials"),
        ("/api/sessions", '{"participant_id": -Infinity}', "participant_id"),
        ("/api/trials", '{"task": "cylinder", "goal": NaN}', "goal"),
    ],
)
def test_a_body_with_a_value_json_cannot_carry_is_a_422_that_says_where(
    client: TestClient, path: str, body: str, where: str
):
    res = client.post(path, content=body, headers={"Content-Type": "application/json"})
    assert res.status_code == 422, res.text
    detail = res.json()["detail"]
    assert any(where in err["loc"] for err in detail), detail


def test_an_id_beyond_the_database_s_integers_is_refused_not_a_server_error(client: TestClient):
    assert client.get(f"/api/trials/{2**63 - 1}").status_code == 404
    res = client.get(f"/api/trials/{2**63}")
    assert res.status_code == 422, res.text
    assert "less than or equal to" in res.text
    assert client.get("/api/trials/0").status_code == 422


def test_estop_stops_and_blocks_trials(client: TestClient):
    ensure_idle(client)
    res = client.post("/api/trials", json={"task": "cylinder", "goal": "near"})
    trial_id = res.json()["id"]
    assert client.post("/api/estop").json() == {"estop": True}
    live = state(client)
    assert live["state"] == "estop"
    assert live["trial"] is None
    assert wait_until(
        lambda: client.get(f"/api/trials/{trial_id}").json()["status"] == "aborted", 5
    )
    refused = client.post("/api/trials", json={"task": "cylinder", "goal": "near"})
    assert refused.status_code == 409
    assert "emergency stop" in refused.json()["detail"]
    assert client.post("/api/estop/release").json() == {"estop": False}
    assert state(client)["state"] == "idle"


def test_gamepad_mappings_round_trip_and_validate(client: TestClient):
    mapping = {
        "gamepad_id": "Logitech Extreme 3D (Vendor: 046d Product: c215)",
        "os": "windows",
        "x_axis": 0,
        "y_axis": 1,
        "twist_axis": 5,
        "dial_axis": 6,
        "grasp_button": 0,
    }
    res = client.put("/api/gamepad-mappings", json=mapping)
    assert res.status_code == 200
    saved = client.get("/api/gamepad-mappings").json()
    assert any(m["twist_axis"] == 5 and m["os"] == "windows" for m in saved)
    bad = client.put("/api/gamepad-mappings", json={**mapping, "twist_axis": 99})
    assert bad.status_code == 422
    bad = client.put("/api/gamepad-mappings", json={**mapping, "extra": 1})
    assert bad.status_code == 422


def test_server_devices_are_refused_while_a_page_gives_the_input(client: TestClient):
    res = client.get("/api/server-devices")
    assert res.status_code == 409
    assert "--input server" in res.json()["detail"]
    assert state(client)["input"] == "page"


def test_export_download_is_a_zip_of_csv_and_codebook(client: TestClient):
    res = client.get("/api/export")
    assert res.status_code == 200
    assert res.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(res.content)) as zf:
        names = set(zf.namelist())
        assert {"trials.csv", "samples.csv", "events.csv", "codebook.csv"} <= names
        trials = zf.read("trials.csv").decode().splitlines()
        assert trials[0].startswith("id,")
        assert len(trials) >= 2


def test_analysis_is_the_report_of_the_database(client: TestClient):
    res = client.get("/api/analysis")
    assert res.status_code == 200, res.text
    assert res.headers["content-type"].startswith("text/html")
    html = res.text
    assert "RQ1" in html and "RQ6" in html and "What was used" in html
    assert "sqlite:" in html  # the database it analysed
    assert "<img" not in html or "data:image/png;base64," in html  # self-contained


def test_loop_stats_explain_missed_ticks_and_collections(client: TestClient):
    """The split of missed ticks and the garbage collections seen while the service runs."""
    gc.collect(0)  # at least one collection since the service started
    loop = client.get("/api/loop-stats").json()["loop"]
    assert 0 <= loop["missed_ticks_waiting_since_reset"] <= loop["missed_ticks_since_reset"]
    collections = loop["garbage_collections"]
    assert set(collections) == {"gen0", "gen1", "gen2"}
    assert collections["gen0"]["count"] >= 1
    assert all(g["max_ms"] <= g["total_ms"] for g in collections.values())


#: A service in a fresh interpreter exports once and says whether ADBC was loaded there.
_EXPORT_PROBE = """
import io, sys, zipfile
from pathlib import Path
from fastapi.testclient import TestClient
from backend.main import create_app
from tests.api.conftest import make_settings

if __name__ == "__main__":
    settings = make_settings(Path(sys.argv[1]), control_process=False)
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        res = c.get("/api/export")
        assert res.status_code == 200, res.text
        with zipfile.ZipFile(io.BytesIO(res.content)) as zf:
            assert zf.read("samples.csv").decode().startswith("trial_id,tick,")
    print("adbc loaded:", "adbc_driver_sqlite" in sys.modules)
"""


def test_the_service_exports_in_a_process_of_its_own(tmp_path: Path):
    """The samples' reader (ADBC, a SQLite library of its own) never loads beside the writer.

    Two copies of SQLite in one process drop each other's file locks, and the service's
    writer holds the database open through sqlite3: the export runs in a child.
    """
    script = tmp_path / "probe.py"
    script.write_text(_EXPORT_PROBE)
    done = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "data")],
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[2],
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "adbc loaded: False" in done.stdout, done.stdout
