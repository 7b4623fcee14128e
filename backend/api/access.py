"""Who may use which route.

Served on loopback (the default), the panel needs no login: only people at
this machine can reach it. Served on any other address, every experimenter
route (``/api/...`` except health and the tablet's own, and the input
WebSocket) requires the experimenter's secret, as a bearer token or as the
cookie that ``POST /api/login`` sets (HttpOnly, SameSite=Strict). The
tablet's routes take the session-scoped tablet token instead (see
``backend.study.service``), which opens nothing else.
"""

from __future__ import annotations

import hmac
from typing import Final

from fastapi import HTTPException, Request, WebSocket, status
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
