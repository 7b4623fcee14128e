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
UNAUTHORIZED_DETAIL: Final = (
    "this service is served on the network: log in with the experimenter's secret"
)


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


def presented_secret(conn: HTTPConnection) -> str | None:
    """The secret a request or WebSocket carries (bearer header, else the login cookie)."""
    return bearer(conn.headers.get("authorization")) or conn.cookies.get(COOKIE_NAME)


def is_experimenter(conn: HTTPConnection) -> bool:
    """Does this request or WebSocket carry the experimenter's secret (bearer or cookie)?"""
    return policy_of(conn).allows(presented_secret(conn))


def require_experimenter(request: Request) -> None:
    """Dependency of the experimenter's routes: 401 without the secret (when one is needed)."""
    if not is_experimenter(request):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            UNAUTHORIZED_DETAIL,
            headers={"WWW-Authenticate": "Bearer"},
        )


def websocket_allowed(websocket: WebSocket) -> bool:
    """May this WebSocket connect (the experimenter's cookie or bearer header)?"""
    return is_experimenter(websocket)


#: Routes under ``/api`` that take no experimenter's secret (the tablet's take its own token).
PUBLIC_API_PATHS: Final = frozenset({"/api/health", "/api/access", "/api/login", "/api/logout"})
PUBLIC_API_PREFIXES: Final = ("/api/tablet/",)


def needs_experimenter(path: str) -> bool:
    """Is ``path`` an experimenter's route (``/api/...`` except the public and tablet ones)?"""
    if not (path == "/api" or path.startswith("/api/")):
        return False
    return path not in PUBLIC_API_PATHS and not path.startswith(PUBLIC_API_PREFIXES)


class ExperimenterGate:
    """ASGI middleware: an experimenter's route without the secret is refused before its body.

    ``require_experimenter`` alone runs after FastAPI has read and parsed the
    body; this answers 401 from the headers, so an anonymous request's body is
    never read (the route's dependency still checks too).
    """

    def __init__(self, app: Any, policy: AccessPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if (
            scope["type"] == "http"
            and self.policy.required
            and needs_experimenter(scope["path"])
            and not self.policy.allows(presented_secret(HTTPConnection(scope)))
        ):
            response = JSONResponse(
                {"detail": UNAUTHORIZED_DETAIL},
                status_code=401,
                headers={"WWW-Authenticate": "Bearer", "Connection": "close"},
            )
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


#: The names a loopback-only service answers to (a browser tab on this machine uses these).
LOOPBACK_NAMES: Final = frozenset({"127.0.0.1", "localhost", "::1"})
_UNSAFE_METHODS: Final = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def _hostname(value: str) -> str:
    """The host of a ``Host`` header or an ``Origin`` (no scheme, port or brackets)."""
    host = value.split("://", 1)[-1].split("/", 1)[0]
    if host.startswith("["):
        return host[1 : host.find("]")]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


_DEFAULT_PORTS: Final = {"http": 80, "https": 443}


def parse_origin(origin: str) -> tuple[str, str, int] | None:
    """``(scheme, host, port)`` of an ``Origin`` header; None when it is not one (``null``)."""
    scheme, sep, rest = origin.strip().partition("://")
    scheme = scheme.lower()
    if not sep or scheme not in _DEFAULT_PORTS or not rest or "/" in rest:
        return None
    host = _hostname(rest).lower()
    port_text = rest[rest.rfind("]") + 1 :] if rest.startswith("[") else rest
    _, colon, port_part = port_text.rpartition(":") if port_text.count(":") == 1 else ("", "", "")
    if colon:
        if not port_part.isdigit():
            return None
        port = int(port_part)
    else:
        port = _DEFAULT_PORTS[scheme]
    return scheme, host, port


def is_own_origin(origin: str, port: int) -> bool:
    """Is ``origin`` this loopback service's own page (http, a loopback name, its port)?"""
    parsed = parse_origin(origin)
    return (
        parsed is not None
        and parsed[0] == "http"
        and parsed[1] in LOOPBACK_NAMES
        and (parsed[2] == port)
    )


class LoopbackGuard:
    """ASGI middleware of a loopback-only service: no login, so no other site may use it.

    Without a secret, two attacks remain open to any web page the experimenter
    visits: DNS rebinding (a page of another site whose name now points at
    127.0.0.1 reads the API: its requests carry that other name as ``Host``)
    and cross-site requests (a page's form or script sends a POST here: it
    carries that page's ``Origin``). Both are refused with 403; a request
    without ``Origin`` (curl, scripts, tests) passes the second check. The
    whole origin is compared (scheme, host and port): a page another program
    serves on this computer (``http://localhost:8888``) is another site.
    """

    def __init__(self, app: Any, port: int) -> None:
        self.app = app
        self.port = port

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] in ("http", "websocket"):
            headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
            reason = None
            host = headers.get("host")
            if host is not None and _hostname(host) not in LOOPBACK_NAMES:
                reason = f"this service answers at 127.0.0.1 or localhost only, not {host!r}"
            origin = headers.get("origin")
            unsafe = scope["type"] == "websocket" or scope.get("method") in _UNSAFE_METHODS
            if reason is None and unsafe and origin and not is_own_origin(origin, self.port):
                reason = f"a request from another site ({origin}) is refused"
            if reason is not None:
                if scope["type"] == "websocket":
                    await send({"type": "websocket.close", "code": 1008, "reason": reason})
                    return
                response = JSONResponse({"detail": reason}, status_code=403)
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
