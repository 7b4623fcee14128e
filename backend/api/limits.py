"""Limits at the door: request bodies capped before they are read, WebSocket messages rate-capped.

``BodyLimit`` (ASGI middleware) answers 413 to a request whose ``Content-Length``
is above the cap without reading a byte of it, and stops one sent in chunks
(no length given) as soon as the bytes received pass the cap: no route ever
holds more than the cap in memory. ``MessageRate`` is a token bucket per
WebSocket connection: a page may send ``rate_per_s`` messages a second on
average, in bursts of up to one second's worth. ``validation_error_handler``
answers a body that fails validation with 422 and what was wrong even when the
body held a value JSON cannot carry back (``NaN``, ``Infinity``, which Python's
JSON reader accepts): FastAPI's own answer quotes the input and failed as a 500.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, Final

from fastapi import Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

#: Default cap on a request body (bytes): the panel's and the tablet's are a few kB at most.
DEFAULT_MAX_BODY_BYTES: Final = 1 << 20


def _detail(limit: int) -> str:
    return f"request body larger than {limit} bytes"


class BodyTooLargeError(HTTPException):
    """A request body passed the cap while it was being received (a 413).

    An HTTP error, so that a route reading its body answers 413 through the
    app's own handler (FastAPI would turn any other error while reading into 400).
    """

    def __init__(self, limit: int) -> None:
        super().__init__(413, _detail(limit), headers={"Connection": "close"})


def _too_large(limit: int) -> JSONResponse:
    headers = {"Connection": "close"}
    return JSONResponse({"detail": _detail(limit)}, status_code=413, headers=headers)


class BodyLimit:
    """ASGI middleware: request bodies larger than ``max_bytes`` get 413, never read whole."""

    def __init__(self, app: Any, max_bytes: int = DEFAULT_MAX_BODY_BYTES) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be > 0, got {max_bytes}")
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_bytes
        for key, value in scope["headers"]:
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared < 0:
                    response = JSONResponse({"detail": "invalid Content-Length"}, status_code=400)
                    await response(scope, receive, send)
                    return
                if declared > limit:
                    await _too_large(limit)(scope, receive, send)
                    return
        received = 0
        started = False

        async def counted_receive() -> Any:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLargeError(limit)
            return message

        async def tracked_send(message: Any) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counted_receive, tracked_send)
        except BodyTooLargeError:
            if started:  # the route answered before reading all of it: nothing more to say
                return
            await _too_large(limit)(scope, receive, send)


class MessageRate:
    """A token bucket: ``allow()`` is False once a sender outruns ``rate_per_s`` (burst: 1 s)."""

    def __init__(self, rate_per_s: float, *, clock: Callable[[], float] = time.monotonic) -> None:
        if not rate_per_s > 0:
            raise ValueError(f"rate_per_s must be > 0, got {rate_per_s}")
        self.rate_per_s = rate_per_s
        self.capacity = rate_per_s
        self.tokens = rate_per_s
        self._clock = clock
        self._last = clock()

    def allow(self) -> bool:
        """Take one message's token; False when there is none left (the sender is too fast)."""
        now = self._clock()
        self.tokens = min(self.capacity, self.tokens + (now - self._last) * self.rate_per_s)
        self._last = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


def _json_safe(value: Any) -> Any:
    """``value`` with every non-finite float written as text (``"NaN"``, ``"Infinity"``)."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value).replace("inf", "Infinity").replace("nan", "NaN")
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


async def validation_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """A request that failed validation: 422 with FastAPI's list of what was wrong."""
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(
        status_code=422, content={"detail": _json_safe(jsonable_encoder(exc.errors()))}
    )
