"""The 3D views through the service: the display behind its link's token, the
experimenter's view behind the login, the views themselves on loopback only."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest
import viser
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from backend.api.views import VIEW_MAX_MESSAGE_BYTES
from backend.config import Settings
from backend.main import create_app

from .conftest import make_settings

SECRET = "s3cret-for-the-views"
AUTH = {"authorization": f"Bearer {SECRET}"}
VISER_PROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def network(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The service as served on the network, with a secret."""
    settings = make_settings(
        tmp_path_factory.mktemp("soalab-views"), host="0.0.0.0", experimenter_secret=SECRET
    )
    with TestClient(create_app(settings), base_url="http://lab-pc:8000") as c:
        yield c


def _display_path(network: TestClient) -> str:
    res = network.get("/api/display", headers=AUTH)
    assert res.status_code == 200, res.text
    body = res.json()
    found = re.fullmatch(r"http://lab-pc:8000(/view/display/[A-Za-z0-9_-]{16,}/)", body["url"])
    assert found, body["url"]
    assert "<svg" in body["qr_svg"]
    return found.group(1)


def test_the_display_link_is_the_experimenters_to_give(network: TestClient):
    assert network.get("/api/display").status_code == 401
    _display_path(network)


def test_the_display_opens_with_its_token_and_without_a_login(network: TestClient):
    path = _display_path(network)
    page = network.get(path)  # no secret: the token is enough
    assert page.status_code == 200, page.text
    assert page.headers["content-type"].startswith("text/html")
    assert "viser" in page.text.lower()
    assert page.headers["referrer-policy"] == "no-referrer"
    with network.websocket_connect(path.rstrip("/"), subprotocols=[VISER_PROTOCOL]) as ws:
        assert isinstance(ws.receive_bytes(), bytes)  # the scene arrives through the relay


@pytest.mark.parametrize(
    "token", ["", "x", "A" * 22, "not-the-token-at-all-0123"], ids=["none", "short", "a", "b"]
)
def test_the_display_is_refused_without_its_token(network: TestClient, token: str):
    res = network.get(f"/view/display/{token}/", headers=AUTH)  # not even the experimenter's
    assert res.status_code == 404
    assert "viser" not in res.text.lower()
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        network.websocket_connect(f"/view/display/{token}", subprotocols=[VISER_PROTOCOL]) as ws,
    ):
        ws.receive_bytes()
    assert closed.value.code in (1000, 1008)


def test_the_display_token_opens_nothing_else(network: TestClient):
    token = _display_path(network).split("/")[3]
    for auth in ({"authorization": f"Bearer {token}"}, {"cookie": f"soalab_experimenter={token}"}):
        assert network.get("/api/sessions", headers=auth).status_code == 401
        assert network.get("/view/experimenter/", headers=auth).status_code == 401


def test_the_experimenters_view_needs_the_login(network: TestClient):
    res = network.get("/view/experimenter/")
    assert res.status_code == 401 and "secret" in res.json()["detail"]
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        network.websocket_connect("/view/experimenter", subprotocols=[VISER_PROTOCOL]) as ws,
    ):
        ws.receive_bytes()
    assert closed.value.code == 1008
    assert network.get("/view/experimenter/", headers=AUTH).status_code == 200
    with network.websocket_connect(
        "/view/experimenter", subprotocols=[VISER_PROTOCOL], headers=AUTH
    ) as ws:
        assert isinstance(ws.receive_bytes(), bytes)


def test_a_page_sending_a_huge_message_to_a_view_is_disconnected(network: TestClient):
    path = _display_path(network).rstrip("/")
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        network.websocket_connect(path, subprotocols=[VISER_PROTOCOL]) as ws,
    ):
        ws.send_bytes(b"\0" * (VIEW_MAX_MESSAGE_BYTES + 1))
        for _ in range(10_000):
            ws.receive_bytes()
    assert closed.value.code == 1009


def test_the_views_themselves_listen_on_loopback_only(network: TestClient):
    rt = network.app.state.runtime
    assert rt.settings.viser_host == "127.0.0.1"
    with pytest.raises(ValueError, match="loopback only"):
        Settings(viser_host="0.0.0.0")
    assert Settings(viser_host="::1").viser_host == "::1"
