"""The 3D views through the service, under its access rules.

Both viser servers listen on loopback only; the service relays their page and
their WebSocket (HTTP and WebSocket proxy) so that other computers reach them
through the service's own port and its checks:

- ``/view/experimenter/``: the experimenter's view, with the overlays; the
  experimenter's login (cookie or bearer header), like every experimenter route.
- ``/view/replay/``: the replay the panel opened (``POST /api/replay``: a
  recorded trial, or two side by side, in ``soalab replay``'s page, run by the
  service in a child process); the experimenter's login, like the live view.
- ``/view/display/<token>/``: the participant display; the display link's own
  token (generated at each start, shown in the panel as a link and a QR code).
  The token opens this page and nothing else. Without it, or with a wrong one,
  the page and its WebSocket are refused (404, close 1008).

viser's page opens its WebSocket at its own address (without the trailing
slash): ``/view/experimenter``, ``/view/replay`` and ``/view/display/<token>``. A page's messages
to a view are capped in size (``VIEW_MAX_MESSAGE_BYTES``) and rate
(``VIEW_MAX_MESSAGES_PER_S``); a page past either is disconnected. The views
take no commands that reach the robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
from typing import Any, Final

import httpx
import segno
import websockets
from fastapi import APIRouter, Depends, HTTPException, Request, WebSocket, status
from fastapi.responses import JSONResponse, RedirectResponse, Response
from starlette.requests import HTTPConnection
from websockets.asyncio.client import ClientConnection, connect
from websockets.typing import Subprotocol

from backend.api.access import UNAUTHORIZED_DETAIL, is_experimenter, require_experimenter
from backend.api.limits import MessageRate
from backend.api.schemas import ReplayOpen
from backend.config import is_loopback
from backend.replay.process import ReplayStartError
from backend.runtime import Runtime

log = logging.getLogger(__name__)

#: Largest message a page may send to a 3D view (bytes): camera moves are a few hundred.
VIEW_MAX_MESSAGE_BYTES: Final = 64 * 1024
#: Messages a second a page may send to a 3D view (bursts of one second's worth).
VIEW_MAX_MESSAGES_PER_S: Final = 1000.0
#: The views' own messages (scene meshes) can be large: what the relay accepts from viser.
_UPSTREAM_MAX_BYTES: Final = 64 * 1024 * 1024
_UPSTREAM: Final = "127.0.0.1"

router = APIRouter()
#: The panel's route for the display link (the experimenter's, like the rest of /api).
api = APIRouter(prefix="/api", dependencies=[Depends(require_experimenter)])

_NOT_FOUND: Final = "no such display link: ask the experimenter for the current one"


def display_token_ok(conn: HTTPConnection, token: str) -> bool:
    """Is ``token`` this run's display token?"""
    expected: str = conn.app.state.display_token
    return hmac.compare_digest(token.encode(), expected.encode())


def _runtime(conn: HTTPConnection) -> Runtime | None:
    rt: Runtime | None = conn.app.state.runtime
    return rt


def _port(conn: HTTPConnection, which: str) -> int | None:
    rt = _runtime(conn)
    if rt is None:
        return None
    return rt.viser_experimenter_port if which == "experimenter" else rt.viser_port


async def _relay_http(request: Request, port: int | None, path: str) -> Response:
    """GET ``path`` from the view on ``port`` and answer with it (compressed as it came)."""
    if port is None:
        return JSONResponse({"detail": "the 3D views are not running"}, status_code=503)
    headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
    url = f"http://{_UPSTREAM}:{port}/{path}"
    try:
        async with httpx.AsyncClient(timeout=10.0) as client:
            upstream = await client.send(
                client.build_request("GET", url, headers=headers), stream=True
            )
            try:
                body = b"".join([chunk async for chunk in upstream.aiter_raw()])
            finally:
                await upstream.aclose()
    except httpx.HTTPError as exc:
        log.warning("3D view on port %s did not answer: %s", port, exc)
        return JSONResponse({"detail": "the 3D view did not answer"}, status_code=502)
    out = {
        "Cache-Control": "no-store",
        "Referrer-Policy": "no-referrer",  # the display's token is in its address
    }
    for name in ("content-type", "content-encoding"):
        if name in upstream.headers:
            out[name] = upstream.headers[name]
    return Response(body, status_code=upstream.status_code, headers=out)


async def _relay_ws(websocket: WebSocket, port: int | None, name: str) -> None:
    """Join the page's WebSocket to the view's, both ways, until either side closes."""
    if port is None:
        await websocket.close(code=1011, reason="the 3D views are not running")
        return
    offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
    try:
        upstream = await connect(
            f"ws://{_UPSTREAM}:{port}/",
            subprotocols=offered or None,
            max_size=_UPSTREAM_MAX_BYTES,
            compression=None,
            open_timeout=5.0,
        )
    except (OSError, TimeoutError, websockets.WebSocketException) as exc:
        log.warning("3D view %s on port %s refused the relay: %s", name, port, exc)
        await websocket.close(code=1011, reason="the 3D view is not running")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)
    tasks = [
        asyncio.create_task(_view_to_page(upstream, websocket)),
        asyncio.create_task(_page_to_view(websocket, upstream, name)),
    ]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        with contextlib.suppress(Exception):
            await upstream.close()
        with contextlib.suppress(Exception):
            await websocket.close()


async def _view_to_page(upstream: ClientConnection, websocket: WebSocket) -> None:
    async for message in upstream:
        if isinstance(message, bytes):
            await websocket.send_bytes(message)
        else:
            await websocket.send_text(message)


async def _page_to_view(websocket: WebSocket, upstream: ClientConnection, name: str) -> None:
    rate = MessageRate(VIEW_MAX_MESSAGES_PER_S)
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        data: bytes | str | None = message.get("bytes")
        if data is None:
            data = message.get("text") or ""
        size = len(data) if isinstance(data, bytes) else len(data.encode())
        if size > VIEW_MAX_MESSAGE_BYTES:
            log.warning(
                "3D view %s: a page's message of %d bytes exceeds %d: disconnected",
                name,
                size,
                VIEW_MAX_MESSAGE_BYTES,
            )
            await websocket.close(code=1009, reason="message too big")
            return
        if not rate.allow():
            log.warning(
                "3D view %s: a page sent more than %g messages a second: disconnected",
                name,
                VIEW_MAX_MESSAGES_PER_S,
            )
            await websocket.close(code=1008, reason="too many messages")
            return
        await upstream.send(data)


def _unauthorized() -> JSONResponse:
    return JSONResponse(
        {"detail": UNAUTHORIZED_DETAIL}, status_code=401, headers={"WWW-Authenticate": "Bearer"}
    )


# -- the experimenter's view ------------------------------------------------------------------


@router.get("/view/experimenter", include_in_schema=False)
def experimenter_view_root() -> RedirectResponse:
    """The view's page lives at the folder's address (its assets are relative)."""
    return RedirectResponse("/view/experimenter/")


@router.get("/view/experimenter/{path:path}", include_in_schema=False)
async def experimenter_view(path: str, request: Request) -> Response:
    """The experimenter's 3D view (behind the experimenter's login)."""
    if not is_experimenter(request):
        return _unauthorized()
    return await _relay_http(request, _port(request, "experimenter"), path)


@router.websocket("/view/experimenter")
async def experimenter_view_socket(websocket: WebSocket) -> None:
    """The experimenter's view's WebSocket (behind the experimenter's login)."""
    if not is_experimenter(websocket):
        await websocket.close(code=1008, reason="log in with the experimenter's secret")
        return
    await _relay_ws(websocket, _port(websocket, "experimenter"), "experimenter")


# -- the replay the panel opened -----------------------------------------------------------

_NO_REPLAY: Final = "no replay is open: choose Replay on a recorded trial in the panel"


def _replay_port(conn: HTTPConnection) -> int | None:
    rt = _runtime(conn)
    return None if rt is None else rt.replay.port


@router.get("/view/replay", include_in_schema=False)
def replay_view_root() -> RedirectResponse:
    """The replay's page lives at the folder's address (its assets are relative)."""
    return RedirectResponse("/view/replay/")


@router.get("/view/replay/{path:path}", include_in_schema=False)
async def replay_view(path: str, request: Request) -> Response:
    """The replay's page (behind the experimenter's login)."""
    if not is_experimenter(request):
        return _unauthorized()
    port = _replay_port(request)
    if port is None:
        return JSONResponse({"detail": _NO_REPLAY}, status_code=404)
    return await _relay_http(request, port, path)


@router.websocket("/view/replay")
async def replay_view_socket(websocket: WebSocket) -> None:
    """The replay page's WebSocket (behind the experimenter's login)."""
    if not is_experimenter(websocket):
        await websocket.close(code=1008, reason="log in with the experimenter's secret")
        return
    port = _replay_port(websocket)
    if port is None:
        await websocket.close(code=1011, reason=_NO_REPLAY)
        return
    await _relay_ws(websocket, port, "replay")


@api.post("/replay")
def open_replay(body: ReplayOpen, request: Request) -> dict[str, Any]:
    """Replay recorded trials (one, or two side by side) at ``/view/replay/``.

    Replaces the replay open before. Refused: a trial that is not there (404),
    still running, or in a blind perception test (409: the replay shows its
    alpha and theta_d), or that the replay cannot read (409, its message).
    """
    rt = _runtime(request)
    if rt is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the service is starting")
    for trial_id in body.trials:
        trial = rt.store.get_trial(trial_id)
        if trial is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no trial {trial_id}")
        if trial.get("status") == "running":
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"trial {trial_id} is still running: replay it once it has ended",
            )
        if rt.study.mask_trials([trial])[0].get("blinded"):
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"trial {trial_id} is in a blind perception test and the replay shows its "
                "alpha: replay it after the test, or unblind the session (with a reason) first",
            )
    try:
        rt.replay.open(body.trials)
    except ReplayStartError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, f"cannot replay: {exc}") from exc
    return {"url": "/view/replay/", "trials": body.trials}


@api.delete("/replay")
def close_replay(request: Request) -> dict[str, bool]:
    """Close the replay, if one is open."""
    rt = _runtime(request)
    if rt is not None:
        rt.replay.stop()
    return {"closed": True}


# -- the participant display -------------------------------------------------------------------


@router.get("/view/display/{token}", include_in_schema=False)
def display_root(token: str, request: Request) -> Response:
    """The display's page lives at the folder's address (its assets are relative)."""
    if not display_token_ok(request, token):
        return JSONResponse({"detail": _NOT_FOUND}, status_code=404)
    return RedirectResponse(f"/view/display/{token}/")


@router.get("/view/display/{token}/{path:path}", include_in_schema=False)
async def display(token: str, path: str, request: Request) -> Response:
    """The participant display (behind the display link's token)."""
    if not display_token_ok(request, token):
        return JSONResponse({"detail": _NOT_FOUND}, status_code=404)
    return await _relay_http(request, _port(request, "display"), path)


@router.websocket("/view/display/{token}")
async def display_socket(websocket: WebSocket, token: str) -> None:
    """The participant display's WebSocket (behind the display link's token)."""
    if not display_token_ok(websocket, token):
        await websocket.close(code=1008, reason=_NOT_FOUND)
        return
    await _relay_ws(websocket, _port(websocket, "display"), "display")


@api.get("/display")
def display_link(request: Request) -> dict[str, Any]:
    """The participant display's link (with its token) and its QR code (SVG)."""
    settings = request.app.state.settings
    base = settings.public_url or str(request.base_url)
    url = f"{base.rstrip('/')}/view/display/{request.app.state.display_token}/"
    warning = None
    if settings.public_url is None and is_loopback(request.url.hostname or ""):
        warning = (
            "the panel was opened at a loopback address, which another computer cannot "
            "reach: serve with --host 0.0.0.0 (or set SOALAB_PUBLIC_URL) for a participant "
            "monitor on another computer"
        )
    qr = segno.make(url, error="m")
    return {"url": url, "qr_svg": qr.svg_inline(scale=4, border=2), "warning": warning}
