"""Who may use which route.

Served on loopback (the default), the panel needs no login: only people at
this machine can reach it. Served on any other address, every experimenter
route (``/api/...`` except health and the tablet's own, and the input
WebSocket) requires the experimenter's secret, as a bearer token or as the
cookie that ``POST /api/login`` sets (HttpOnly, SameSite=Strict). The
tablet's routes take the session-scoped tablet token instead (see
``backend.study.service``), which opens nothing else. A loopback service
refuses other sites' pages (``LoopbackGuard``).
"""

from __future__ import annotations

import hmac
from typing import Any, Final

from fastapi import HTTPException, Request, WebSocket, status
from fastapi.responses import JSONResponse
from starlette.requests import HTTPConnection

COOKIE_NAME: Final = "soalab_experimenter"


class AccessPolicy:
    """Whether a secret is required, and checking it."""

    def __init__(self, secret: str | None, *, required: bool) -> None:
        if required and not secret:
            raise ValueError("a non-loopback service needs an experimenter secret")
        self.secret = secret
        self.required = required

    def allows(self, token: str | None) -> bool:
        """Is ``token`` the experimenter's secret (always true when none is required)?"""
        if not self.required:
            return True
        return (
            token is not None
            and self.secret is not None
            and hmac.compare_digest(token.encode(), self.secret.encode())
        )


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def policy_of(conn: HTTPConnection) -> AccessPolicy:
    """The app's access policy (set by ``create_app``)."""
    policy: AccessPolicy | None = getattr(conn.app.state, "access", None)
    if policy is None:  # pragma: no cover - set by create_app
        raise RuntimeError("no access policy configured")
    return policy


def is_experimenter(conn: HTTPConnection) -> bool:
    """Does this request or WebSocket carry the experimenter's secret (bearer or cookie)?"""
    token = bearer(conn.headers.get("authorization")) or conn.cookies.get(COOKIE_NAME)
    return policy_of(conn).allows(token)


def require_experimenter(request: Request) -> None:
    """Dependency of the experimenter's routes: 401 without the secret (when one is needed)."""
    if not is_experimenter(request):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this service is served on the network: log in with the experimenter's secret",
            headers={"WWW-Authenticate": "Bearer"},
        )


def websocket_allowed(websocket: WebSocket) -> bool:
    """May this WebSocket connect (the experimenter's cookie or bearer header)?"""
    return is_experimenter(websocket)


#: The names a loopback-only service answers to (a browser tab on this machine uses these).
LOOPBACK_NAMES: Final = frozenset({"127.0.0.1", "localhost", "::1"})
_UNSAFE_METHODS: Final = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def _hostname(value: str) -> str:
    """The host of a ``Host`` header or an ``Origin`` (no scheme, port or brackets)."""
    host = value.split("://", 1)[-1].split("/", 1)[0]
    if host.startswith("["):
        return host[1 : host.find("]")]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class LoopbackGuard:
    """ASGI middleware of a loopback-only service: no login, so no other site may use it.

    Without a secret, two attacks remain open to any web page the experimenter
    visits: DNS rebinding (a page of another site whose name now points at
    127.0.0.1 reads the API: its requests carry that other name as ``Host``)
    and cross-site requests (a page's form or script sends a POST here: it
    carries that page's ``Origin``). Both are refused with 403; a request
    without ``Origin`` (curl, scripts, tests) passes the second check.
    """

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] in ("http", "websocket"):
            headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
            reason = None
            host = headers.get("host")
            if host is not None and _hostname(host) not in LOOPBACK_NAMES:
                reason = f"this service answers at 127.0.0.1 or localhost only, not {host!r}"
            origin = headers.get("origin")
            unsafe = scope["type"] == "websocket" or scope.get("method") in _UNSAFE_METHODS
            if reason is None and unsafe and origin and _hostname(origin) not in LOOPBACK_NAMES:
                reason = f"a request from another site ({origin}) is refused"
            if reason is not None:
                if scope["type"] == "websocket":
                    await send({"type": "websocket.close", "code": 1008, "reason": reason})
                    return
                response = JSONResponse({"detail": reason}, status_code=403)
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
