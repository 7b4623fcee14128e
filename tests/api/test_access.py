"""Who may use which route: off loopback, the experimenter's secret opens the panel's API.

The policy depends on ``Settings.host`` only (TestClient connects from
"testclient"): served on ``0.0.0.0`` every ``/api`` route but health, access,
login, logout and the tablet's own needs the secret, as a bearer token or as
the cookie ``POST /api/login`` sets; the input WebSocket too. On loopback
nothing asks for it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from starlette.websockets import WebSocketDisconnect

from backend.api.access import COOKIE_NAME, AccessPolicy
from backend.config import Settings
from backend.main import access_policy, create_app
from tests.api.conftest import make_settings

SECRET = "correct-horse-battery-staple"
BEARER = {"Authorization": f"Bearer {SECRET}"}

#: Experimenter routes, and a request each that succeeds with the secret.
PROTECTED: list[tuple[str, str, dict[str, Any] | None, int]] = [
    ("GET", "/api/state", None, 200),
    ("GET", "/api/trials", None, 200),
    ("GET", "/api/tasks", None, 200),
    ("GET", "/api/loop-stats", None, 200),
    ("POST", "/api/loop-stats/reset", None, 200),
    ("GET", "/api/gamepad-mappings", None, 200),
    ("GET", "/api/participants", None, 200),
    ("GET", "/api/sessions", None, 200),
    ("GET", "/api/export", None, 200),
    ("GET", "/api/analysis", None, 200),
    ("POST", "/api/estop", None, 200),
    ("POST", "/api/estop/release", None, 200),
    ("POST", "/api/scene/reset", {"task": "cylinder", "goal": "far"}, 200),
]
#: More experimenter routes, only checked for the refusal (401 before any validation).
REFUSED_ONLY: list[tuple[str, str, dict[str, Any] | None]] = [
    ("POST", "/api/trials", {"task": "cylinder", "goal": "far"}),
    ("POST", "/api/trials", None),
    ("POST", "/api/trials/current/stop", None),
    ("GET", "/api/trials/1", None),
    ("PUT", "/api/gamepad-mappings", {"gamepad_id": "x", "os": "linux"}),
    ("POST", "/api/participants", {"code": "P01"}),
    ("GET", "/api/participants/1", None),
    ("GET", "/api/participants/1/plan", None),
    ("POST", "/api/sessions", {"participant_id": 1}),
    ("GET", "/api/sessions/1", None),
    ("POST", "/api/sessions/1/actions", {"action": "continue"}),
    ("POST", "/api/sessions/1/tablet", None),
    ("GET", "/api/server-devices", None),
    ("PUT", "/api/input", {"input": "server"}),
]


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The service as served on the network, with a known secret."""
    settings = make_settings(
        tmp_path_factory.mktemp("soalab-access"), host="0.0.0.0", experimenter_secret=SECRET
    )
    assert not settings.loopback_only
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def fresh(client: TestClient) -> Iterator[TestClient]:
    """The shared client without cookies, and without them again afterwards."""
    client.cookies.clear()
    yield client
    client.cookies.clear()


def call(
    client: TestClient,
    method: str,
    path: str,
    body: dict[str, Any] | None,
    headers: dict[str, str] | None = None,
):
    return client.request(method, path, json=body, headers=headers)


def assert_refused(res: Any) -> None:
    assert res.status_code == 401, res.text
    assert "experimenter's secret" in res.json()["detail"]
    assert res.headers["www-authenticate"] == "Bearer"


# -- open routes --------------------------------------------------------------------------


def test_open_routes_need_no_secret(fresh: TestClient):
    assert fresh.get("/api/health").status_code == 200
    assert fresh.get("/api/access").json() == {"login_required": True, "logged_in": False}
    assert fresh.post("/api/logout").status_code == 200
    # The pages themselves (the panel then asks for the secret).
    assert fresh.get("/", follow_redirects=True).status_code == 200
    assert fresh.get("/static/tablet.js").status_code == 200
    assert fresh.get("/tablet/1").status_code == 200
    assert fresh.get("/favicon.ico").status_code == 200  # before any login, on every page


# -- refusals -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [(m, p, b) for m, p, b, _ in PROTECTED] + REFUSED_ONLY,
    ids=lambda v: v if isinstance(v, str) else None,
)
@pytest.mark.parametrize(
    "headers",
    [
        None,
        {"Authorization": "Bearer wrong-secret-000000"},
        {"Authorization": f"Basic {SECRET}"},
        {"Authorization": SECRET},
        {"Authorization": "Bearer "},
    ],
    ids=["none", "wrong", "basic", "bare", "empty"],
)
def test_experimenter_routes_refuse_without_the_secret(
    fresh: TestClient,
    method: str,
    path: str,
    body: dict[str, Any] | None,
    headers: dict[str, str] | None,
):
    assert_refused(call(fresh, method, path, body, headers))


def test_a_wrong_cookie_is_refused(fresh: TestClient):
    fresh.cookies.set(COOKIE_NAME, "wrong-secret-000000")
    assert_refused(fresh.get("/api/state"))
    assert fresh.get("/api/access").json() == {"login_required": True, "logged_in": False}


# -- the secret opens them ----------------------------------------------------------------


@pytest.mark.parametrize(("method", "path", "body", "status"), PROTECTED)
def test_the_secret_as_bearer_opens_every_route(
    fresh: TestClient, method: str, path: str, body: dict[str, Any] | None, status: int
):
    res = call(fresh, method, path, body, BEARER)
    assert res.status_code == status, res.text
    if path == "/api/export":
        assert res.headers["content-type"] == "application/zip"
    # The scheme is case-insensitive.
    headers = {"Authorization": f"bearer {SECRET}"}
    assert call(fresh, "GET", "/api/state", None, headers).status_code == 200


def test_login_sets_a_cookie_that_opens_the_routes(fresh: TestClient):
    wrong = fresh.post("/api/login", json={"secret": "wrong-secret-000000"})
    assert wrong.status_code == 401
    assert "set-cookie" not in wrong.headers
    assert COOKIE_NAME not in fresh.cookies
    assert fresh.post("/api/login", json={}).status_code == 422
    assert fresh.post("/api/login", json={"secret": SECRET, "remember": True}).status_code == 422

    res = fresh.post("/api/login", json={"secret": SECRET})
    assert res.status_code == 200, res.text
    assert res.json() == {"logged_in": True}
    cookie = res.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}=")
    assert "HttpOnly" in cookie
    assert "samesite=strict" in cookie.lower()
    assert fresh.cookies.get(COOKIE_NAME) == SECRET
    assert fresh.get("/api/access").json() == {"login_required": True, "logged_in": True}
    for method, path, body, status in PROTECTED:
        assert call(fresh, method, path, body).status_code == status, path

    out = fresh.post("/api/logout")
    assert out.json() == {"logged_in": False}
    assert COOKIE_NAME not in fresh.cookies
    assert_refused(fresh.get("/api/state"))


# -- the input WebSocket ------------------------------------------------------------------


def test_the_input_websocket_needs_the_secret(fresh: TestClient):
    for headers in ({}, {"Authorization": "Bearer wrong-secret-000000"}):
        with (
            pytest.raises(WebSocketDisconnect) as refused,
            fresh.websocket_connect("/ws/input?name=test", headers=headers) as ws,
        ):
            ws.receive_json()
        assert refused.value.code == 1008
        assert "secret" in refused.value.reason

    with fresh.websocket_connect("/ws/input?name=test", headers=BEARER) as ws:
        assert ws.receive_json()["type"] == "lease"

    assert fresh.post("/api/login", json={"secret": SECRET}).status_code == 200
    with fresh.websocket_connect("/ws/input?name=test") as ws:  # the login cookie
        assert ws.receive_json()["type"] == "lease"


# -- the tablet's routes ------------------------------------------------------------------


def test_tablet_routes_take_the_tablet_token_and_nothing_else(fresh: TestClient):
    pid = fresh.post("/api/participants", json={"code": "ACC01", "seed": 1}, headers=BEARER)
    assert pid.status_code == 201, pid.text
    session = fresh.post("/api/sessions", json={"participant_id": pid.json()["id"]}, headers=BEARER)
    sid = session.json()["id"]
    pairing = fresh.post(f"/api/sessions/{sid}/tablet", headers=BEARER).json()
    token = pairing["url"].partition("#token=")[2]
    tablet = {"Authorization": f"Bearer {token}"}

    # The tablet needs no experimenter secret ...
    res = fresh.get(f"/api/tablet/{sid}/screen", headers=tablet)
    assert res.status_code == 200 and res.json()["state"] == "waiting"
    # ... the experimenter's secret is no tablet token ...
    assert fresh.get(f"/api/tablet/{sid}/screen", headers=BEARER).status_code == 401
    assert fresh.get(f"/api/tablet/{sid}/screen").status_code == 401
    # ... and the tablet's token opens nothing of the experimenter's.
    for method, path, body, _ in PROTECTED:
        assert_refused(call(fresh, method, path, body, tablet))
    assert_refused(fresh.get(f"/api/sessions/{sid}", headers=tablet))
    assert_refused(fresh.post(f"/api/sessions/{sid}/tablet", headers=tablet))
    with (
        pytest.raises(WebSocketDisconnect),
        fresh.websocket_connect("/ws/input?name=tablet", headers=tablet) as ws,
    ):
        ws.receive_json()


# -- the policy ---------------------------------------------------------------------------


def test_a_secret_is_generated_and_logged_when_none_is_set(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
):
    settings = Settings(host="0.0.0.0", data_dir=tmp_path, experimenter_secret=None)
    with caplog.at_level(logging.WARNING, logger="backend.main"):
        policy = access_policy(settings)
        other = access_policy(settings)
    assert policy.required
    assert policy.secret is not None and len(policy.secret) >= 12
    assert other.secret != policy.secret  # a new one each run
    logged = [r.getMessage() for r in caplog.records if r.name == "backend.main"]
    assert any(policy.secret in m and "0.0.0.0" in m for m in logged), logged
    assert policy.allows(policy.secret)
    assert not policy.allows(None) and not policy.allows("") and not policy.allows("x")


def test_a_configured_secret_is_not_logged(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    settings = Settings(host="192.168.1.20", data_dir=tmp_path, experimenter_secret=SECRET)
    with caplog.at_level(logging.DEBUG):
        policy = access_policy(settings)
    assert policy.required and policy.secret == SECRET
    assert SECRET not in caplog.text
    assert SECRET not in repr(settings)


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"])
def test_loopback_needs_no_secret(tmp_path: Path, host: str):
    policy = access_policy(Settings(host=host, data_dir=tmp_path))
    assert not policy.required
    assert policy.allows(None)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.20", "lab-pc.local"])
def test_every_other_address_needs_the_secret(tmp_path: Path, host: str):
    policy = access_policy(Settings(host=host, data_dir=tmp_path, experimenter_secret=SECRET))
    assert policy.required
    assert not policy.allows(None)


def test_secret_rules():
    with pytest.raises(ValueError, match="needs an experimenter secret"):
        AccessPolicy(None, required=True)
    with pytest.raises(ValidationError):
        Settings(host="0.0.0.0", experimenter_secret="short")


def test_a_loopback_service_asks_for_nothing(tmp_path: Path):
    with TestClient(
        create_app(make_settings(tmp_path, host="127.0.0.1")), base_url="http://127.0.0.1"
    ) as c:
        assert c.get("/api/access").json() == {"login_required": False, "logged_in": True}
        assert c.get("/api/state").status_code == 200
        assert c.get("/api/sessions").status_code == 200
        assert c.post("/api/login", json={"secret": "anything"}).json() == {"logged_in": True}
        assert COOKIE_NAME not in c.cookies  # nothing to remember
        with c.websocket_connect("ws://127.0.0.1/ws/input?name=test") as ws:
            assert ws.receive_json()["type"] == "lease"


@pytest.fixture(scope="module")
def loopback(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The service as served on loopback (no secret)."""
    settings = make_settings(tmp_path_factory.mktemp("soalab-loopback"), host="127.0.0.1")
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        yield c


@pytest.mark.parametrize("host", ["127.0.0.1:8000", "localhost:8000", "[::1]:8000", "localhost"])
def test_a_loopback_service_answers_its_own_names(loopback: TestClient, host: str):
    assert loopback.get("/api/sessions", headers={"host": host}).status_code == 200


def test_a_loopback_service_refuses_other_names_and_other_sites(loopback: TestClient):
    client = loopback
    # DNS rebinding: another site's name pointed at 127.0.0.1 reads nothing.
    res = client.get("/api/sessions", headers={"host": "evil.example:8000"})
    assert res.status_code == 403 and "127.0.0.1 or localhost only" in res.json()["detail"]
    assert client.get("/api/health", headers={"host": "evil.example"}).status_code == 403
    # A page of another site cannot act here (a form post needs no CORS)...
    before = client.get("/api/participants").json()
    res = client.post(
        "/api/participants",
        json={"code": "EVIL1"},
        headers={"origin": "https://evil.example"},
    )
    assert res.status_code == 403 and "another site" in res.json()["detail"]
    assert client.post("/api/estop", headers={"origin": "null"}).status_code == 403
    assert client.get("/api/participants").json() == before  # nothing changed
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        client.websocket_connect(
            "ws://127.0.0.1/ws/input?name=x", headers={"origin": "https://evil.example"}
        ) as ws,
    ):
        ws.receive_json()
    assert closed.value.code == 1008
    # ...while the panel's own page (its origin is this service) can, and so can scripts.
    own = f"http://127.0.0.1:{client.app.state.settings.port}"
    ok = client.post("/api/participants", json={"code": "GUARD1"}, headers={"origin": own})
    assert ok.status_code == 201
    assert client.get("/api/state", headers={"origin": "https://evil.example"}).status_code == 200


def test_a_network_service_relies_on_its_secret_not_on_names(tmp_path: Path):
    settings = make_settings(tmp_path, host="0.0.0.0", experimenter_secret="s3cret-for-tests")
    with TestClient(create_app(settings), base_url="http://lab-pc.example") as c:
        headers = {"authorization": "Bearer s3cret-for-tests", "origin": "http://lab-pc.example"}
        assert c.get("/api/sessions", headers=headers).status_code == 200
