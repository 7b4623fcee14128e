"""Limits at the door: body cap, the secret before the body, the whole origin, message caps."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from starlette.websockets import WebSocketDisconnect

from backend.api.access import is_own_origin, needs_experimenter, require_experimenter
from backend.api.limits import MessageRate
from backend.main import create_app

from .conftest import make_settings

SECRET = "s3cret-for-the-door"
NEUTRAL = {"type": "input", "x": 0.0, "y": 0.0, "twist": 0.0, "grasp": False, "alpha": 0.5}


def _participants(client: TestClient) -> list[dict]:
    res = client.get("/api/participants")
    assert res.status_code == 200, res.text
    return res.json()


# -- request bodies -----------------------------------------------------------------------


def test_a_body_above_the_cap_is_refused_before_it_is_read(client: TestClient):
    cap = client.app.state.settings.max_request_body_bytes
    assert cap == 1 << 20  # the default: 1 MB
    before = _participants(client)
    body = json.dumps({"code": "BIG1", "notes": "x" * (cap + 10)}).encode()
    res = client.post(
        "/api/participants", content=body, headers={"content-type": "application/json"}
    )
    assert res.status_code == 413 and str(cap) in res.json()["detail"]
    assert _participants(client) == before  # nothing changed


def test_a_body_without_a_length_is_cut_as_soon_as_it_passes_the_cap(client: TestClient):
    cap = client.app.state.settings.max_request_body_bytes
    before = _participants(client)

    def chunks() -> Iterator[bytes]:  # Transfer-Encoding: chunked, no Content-Length
        yield b'{"code": "BIG2", "notes": "'
        for _ in range(3 * cap // 65536):
            yield b"x" * 65536
        yield b'"}'

    res = client.post(
        "/api/participants", content=chunks(), headers={"content-type": "application/json"}
    )
    assert res.status_code == 413
    assert _participants(client) == before


def test_a_body_under_the_cap_reaches_its_route(client: TestClient):
    notes = "n" * 200_000  # 200 kB: over any real panel body, under the cap
    res = client.post("/api/participants", json={"code": "SMALL1", "notes": notes})
    # Read and judged by the route itself: its notes are too long, not the body too large.
    assert res.status_code == 422
    assert res.json()["detail"][0]["type"] == "string_too_long"


@pytest.fixture(scope="module")
def network(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The service as served on the network, with a secret."""
    settings = make_settings(
        tmp_path_factory.mktemp("soalab-door"), host="0.0.0.0", experimenter_secret=SECRET
    )
    with TestClient(create_app(settings), base_url="http://lab-pc.example") as c:
        yield c


def test_the_secret_is_checked_before_the_body_is_read(network: TestClient):
    # Not JSON at all: parsed, it would be a 422; refused first, it is a 401.
    garbage = b"{" * 500_000
    headers = {"content-type": "application/json"}
    res = network.post("/api/participants", content=garbage, headers=headers)
    assert res.status_code == 401 and "secret" in res.json()["detail"]
    # An anonymous body over the cap is refused for want of the secret, unread.
    huge = b"x" * (3 << 20)
    assert network.post("/api/participants", content=huge, headers=headers).status_code == 401
    # With the secret the same garbage reaches the route, which refuses it as garbage.
    auth = {**headers, "authorization": f"Bearer {SECRET}"}
    assert network.post("/api/participants", content=garbage, headers=auth).status_code == 422
    assert network.post("/api/participants", content=huge, headers=auth).status_code == 413
    # The tablet's and the public routes are not the experimenter's.
    assert network.get("/api/health").status_code == 200
    assert network.post("/api/login", json={"secret": SECRET}).status_code == 200


def test_the_door_knows_every_experimenter_route(network: TestClient):
    routes = [r for r in network.app.routes if isinstance(r, APIRoute)]
    assert routes
    for route in routes:
        guarded = any(d.call is require_experimenter for d in route.dependant.dependencies)
        assert needs_experimenter(route.path) == guarded, route.path


# -- origins --------------------------------------------------------------------------------


def test_a_page_of_another_program_on_this_computer_is_another_site(client: TestClient):
    port = client.app.state.settings.port
    before = _participants(client)
    for origin in (
        "http://localhost:1",
        f"http://localhost:{port + 1}",
        f"https://127.0.0.1:{port}",
        "http://127.0.0.1",
        f"http://evil.example:{port}",
    ):
        res = client.post("/api/participants", json={"code": "ORIG1"}, headers={"origin": origin})
        assert res.status_code == 403, (origin, res.text)
        assert "another site" in res.json()["detail"]
    assert _participants(client) == before
    for i, own in enumerate(
        (f"http://127.0.0.1:{port}", f"http://localhost:{port}", f"http://[::1]:{port}")
    ):
        res = client.post("/api/participants", json={"code": f"OWN{i}"}, headers={"origin": own})
        assert res.status_code == 201, (own, res.text)


@given(port=st.integers(1, 65535), other=st.integers(1, 65535))
def test_only_the_services_own_port_is_its_origin(port: int, other: int):
    assert is_own_origin(f"http://localhost:{port}", port)
    assert is_own_origin(f"http://127.0.0.1:{port}", port)
    assert is_own_origin(f"http://localhost:{other}", port) == (other == port)
    assert not is_own_origin(f"https://localhost:{port}", port)
    assert not is_own_origin(f"http://localhost.evil.example:{port}", port)
    assert not is_own_origin("null", port)


# -- WebSocket messages ---------------------------------------------------------------------


def test_message_rate_allows_its_rate_and_refuses_a_flood():
    now = [0.0]
    rate = MessageRate(240.0, clock=lambda: now[0])
    for _ in range(60 * 10):  # ten seconds of the panel's 60 a second
        now[0] += 1 / 60
        assert rate.allow()
    allowed = sum(rate.allow() for _ in range(10_000))  # 10,000 in the same instant
    assert allowed <= 240


def test_a_page_flooding_the_socket_is_closed_and_its_input_dropped(client: TestClient):
    hub = client.app.state.runtime.service.hub
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        client.websocket_connect("ws://127.0.0.1/ws/input?name=flood") as ws,
    ):
        ws.send_json({"type": "claim", "force": True})
        for _ in range(10_000):
            ws.send_json(NEUTRAL)
        for _ in range(20_000):
            ws.receive_json()
    assert closed.value.code == 1008
    assert hub.driver is None  # the lease is free and the page's input gone: the arm stops
    rt = client.app.state.runtime
    rt.store.flush()
    rejected = [e for e in rt.store.list_events(limit=10_000) if e["kind"] == "input_rejected"]
    assert any("messages a second" in e["detail"]["error"] for e in rejected)


def test_a_page_at_the_panels_rate_stays_connected(client: TestClient):
    hub = client.app.state.runtime.service.hub
    with client.websocket_connect("ws://127.0.0.1/ws/input?name=steady") as ws:
        ws.send_json({"type": "claim", "force": True})
        for _ in range(300):  # about 3 s at 100 a second: above the panel's 60
            ws.send_json(NEUTRAL)
            time.sleep(0.01)
        ws.send_json({"type": "release"})
        for _ in range(200):
            msg = ws.receive_json()
            if msg["type"] == "lease" and not msg["driver"]:
                break
        else:
            raise AssertionError("the release was never acknowledged")
    assert hub.driver is None


def test_a_secret_set_on_loopback_is_honoured(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    settings = make_settings(tmp_path, host="127.0.0.1", experimenter_secret=SECRET)
    with (
        caplog.at_level(logging.WARNING, logger="backend.main"),
        TestClient(create_app(settings), base_url="http://127.0.0.1") as c,
    ):
        assert c.get("/api/access").json() == {"login_required": True, "logged_in": False}
        assert c.get("/api/sessions").status_code == 401
        auth = {"authorization": f"Bearer {SECRET}"}
        assert c.get("/api/sessions", headers=auth).status_code == 200
    assert any("asks for it" in r.getMessage() for r in caplog.records)
    assert SECRET not in caplog.text
