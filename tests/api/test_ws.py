"""The input WebSocket: driving, the lease, and every kind of bad input."""

from __future__ import annotations

import json
import time

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.control.service import wait_until

NEUTRAL = {"type": "input", "x": 0.0, "y": 0.0, "twist": 0.0, "grasp": False, "alpha": 0.5}


def receive(ws, kind: str, limit: int = 50) -> dict:
    for _ in range(limit):
        msg = ws.receive_json()
        if msg["type"] == kind:
            return msg
    raise AssertionError(f"no {kind!r} message")


def start_trial(client: TestClient, **body: object) -> int:
    client.post("/api/estop/release")
    if client.get("/api/state").json()["trial"] is not None:
        client.post("/api/trials/current/stop")
    res = client.post("/api/trials", json={"task": "cylinder", "goal": "far", **body})
    assert res.status_code == 201, res.text
    return int(res.json()["id"])


def events(client: TestClient, kind: str) -> list[dict]:
    rt = client.app.state.runtime
    rt.store.flush()
    return [e for e in rt.store.list_events(limit=10_000) if e["kind"] == kind]


def test_driving_moves_the_arm_and_the_dial_sets_alpha(client: TestClient):
    start_trial(client, alpha_mode="dial", alpha=0.5)
    with client.websocket_connect("ws://127.0.0.1/ws/input?name=driver") as ws:
        lease = receive(ws, "lease")
        assert lease["driver"] is True
        x0 = client.get("/api/state").json()["p_tcp"][0]
        for _ in range(60):  # about 0.6 s of "stick forward" at 100 Hz
            ws.send_text(json.dumps({**NEUTRAL, "y": 1.0, "alpha": 0.0}))
            time.sleep(0.01)
        live = client.get("/api/state").json()
        assert live["alpha"] == 0.0
        assert live["p_tcp"][0] > x0 + 0.02
        assert live["stale_input"] is False
    # The driver left: its input is gone and the arm holds.
    assert wait_until(lambda: client.get("/api/state").json()["stale_input"], 1.0)
    client.post("/api/trials/current/stop")


def test_a_grasp_at_the_top_face_is_refused_and_the_panel_is_told(client: TestClient):
    """The lift would leave the box: no grasp, an event, and the reason in the live state."""
    trial_id = start_trial(client, alpha_mode="fixed", alpha=0.0)
    with client.websocket_connect("ws://127.0.0.1/ws/input") as ws:
        receive(ws, "lease")
        for _ in range(150):  # about 1.5 s of "up" at 100 Hz: 0.1 m up to the top face
            ws.send_text(json.dumps({**NEUTRAL, "twist": 1.0}))
            time.sleep(0.01)
        assert client.get("/api/state").json()["p_tcp"][2] > 0.499
        for _ in range(20):
            ws.send_text(json.dumps({**NEUTRAL, "grasp": True}))
            time.sleep(0.01)
        live = client.get("/api/state").json()
        assert live["grasp_refused"] == "too close to the workspace edge"
        assert live["grasp_phase"] == "idle"
    refused = events(client, "grasp_refused")
    assert refused and refused[-1]["trial_id"] == trial_id
    assert refused[-1]["detail"]["reason"] == "too close to the workspace edge"
    client.post("/api/trials/current/stop")


def test_stale_input_stops_the_arm(client: TestClient):
    start_trial(client, alpha_mode="fixed", alpha=0.0)
    with client.websocket_connect("ws://127.0.0.1/ws/input") as ws:
        receive(ws, "lease")
        for _ in range(30):
            ws.send_text(json.dumps({**NEUTRAL, "y": 1.0}))
            time.sleep(0.01)
        time.sleep(0.3)  # the page stops sending (hidden tab) but stays connected
        a = client.get("/api/state").json()
        assert a["stale_input"] is True
        assert a["a_out"] == [0.0, 0.0, 0.0]
        time.sleep(0.1)
        b = client.get("/api/state").json()
        assert max(abs(p - q) for p, q in zip(a["p_tcp"], b["p_tcp"], strict=True)) < 1e-3
    client.post("/api/trials/current/stop")


@pytest.mark.parametrize(
    ("message", "error"),
    [
        ("not json", "not JSON"),
        ("[1, 2]", "JSON object"),
        (json.dumps({"type": "teleport"}), "unknown message type"),
        (json.dumps({**NEUTRAL, "x": 1.5}), "axis x"),
        (json.dumps({**NEUTRAL, "alpha": 2}), "alpha"),
        (json.dumps({**NEUTRAL, "y": "fast"}), "y must be"),
        (json.dumps({**NEUTRAL, "grasp": 1}), "grasp must be"),
        (json.dumps({**NEUTRAL, "speed": 3}), "unknown input field"),
        (json.dumps({"type": "input", "x": 0}), "missing input field"),
        ('{"type": "input", "x": NaN, "y": 0, "twist": 0, "grasp": false, "alpha": 0.5}', "axis x"),
        (
            '{"type": "input", "x": 0, "y": Infinity, "twist": 0, "grasp": false, "alpha": 0.5}',
            "axis y",
        ),
    ],
)
def test_bad_input_is_refused_logged_and_never_moves_the_arm(client: TestClient, message, error):
    start_trial(client, alpha_mode="fixed", alpha=0.0)
    before = len(events(client, "input_rejected"))
    with client.websocket_connect("ws://127.0.0.1/ws/input?name=bad") as ws:
        receive(ws, "lease")
        ws.send_text(message)
        reply = receive(ws, "error")
        assert error in reply["error"]
        live = client.get("/api/state").json()
        assert live["a_out"] == [0.0, 0.0, 0.0]
    assert wait_until(lambda: len(events(client, "input_rejected")) > before, 2.0)
    client.post("/api/trials/current/stop")


def test_oversized_message_closes_the_connection(client: TestClient):
    with client.websocket_connect("ws://127.0.0.1/ws/input") as ws:
        receive(ws, "lease")
        ws.send_text(json.dumps({**NEUTRAL, "pad": "x" * 10_000}))
        with pytest.raises(WebSocketDisconnect) as info:
            for _ in range(50):
                ws.receive_json()
        assert info.value.code == 1009


def test_only_the_lease_holder_drives_and_the_experimenter_can_take_over(client: TestClient):
    start_trial(client, alpha_mode="fixed", alpha=0.0)
    with client.websocket_connect("ws://127.0.0.1/ws/input?name=first") as first:
        assert receive(first, "lease")["driver"] is True
        with client.websocket_connect("ws://127.0.0.1/ws/input?name=second") as second:
            lease = receive(second, "lease")
            assert lease["driver"] is False
            second.send_text(json.dumps({**NEUTRAL, "y": 1.0}))
            assert "does not hold the driving lease" in receive(second, "error")["error"]
            second.send_text(json.dumps({"type": "claim", "force": False}))
            assert "held by" in receive(second, "error")["error"]
            second.send_text(json.dumps({"type": "claim", "force": True}))
            assert receive(second, "lease")["driver"] is True
            assert receive(first, "lease")["driver"] is False
            first.send_text(json.dumps(NEUTRAL))
            assert "does not hold" in receive(first, "error")["error"]
    changes = events(client, "lease_change")
    assert any(e["detail"]["reason"] == "taken over" for e in changes)
    client.post("/api/trials/current/stop")


def test_the_state_push_never_waits_on_the_view_process(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
):
    """The push shares its event loop with the joystick input: no pipe round trip on it.

    The view's figures (a round trip to its process, up to 250 ms) stay at
    ``/api/loop-stats``, which the panel asks for off the input path.
    """
    rt = client.app.state.runtime
    assert rt.view is not None
    calls: list[float] = []
    real_stats = rt.view.stats

    def counted_stats(*args: object, **kwargs: object) -> dict:
        calls.append(time.monotonic())
        return real_stats(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(rt.view, "stats", counted_stats)
    with client.websocket_connect("ws://127.0.0.1/ws/input?name=watcher") as ws:
        pushes = [receive(ws, "state") for _ in range(8)]  # about 0.8 s of pushes
    assert all("view" not in push for push in pushes)
    assert calls == []
    # The figures are still served where the panel reads them (and this test can fail).
    assert client.get("/api/loop-stats").json()["view"]["alive"] is True
    assert len(calls) == 1
