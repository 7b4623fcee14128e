"""The input WebSocket: pages send joystick, dial and button input; the server pushes live state.

Protocol (JSON text messages):

- page -> server ``{"type": "input", "x": .., "y": .., "twist": .., "grasp": .., "alpha": ..}``
  (axes in [-1, 1], alpha in [0, 1]; every field required), at the page's
  frame rate; stamped with the time of receipt, taken the moment the message
  is read off the socket (before it is parsed). Optional: ``"dial"``
  (``"relative"``, the default, or ``"absolute"``) and ``"dial_epoch"`` (the
  newest dial reset the page applied, from the state's ``dial.epoch``); see
  ``backend.inputs.hub``. No other fields.
- page -> server ``{"type": "claim", "force": false}`` asks for the driving lease
  (``force`` takes it over: the experimenter); ``{"type": "release"}`` gives it up.
- server -> page ``{"type": "lease", "driver": bool, "holder": id|null, "you": id}``
  whenever the lease changes; ``{"type": "state", ...}`` about 10 times a second;
  ``{"type": "error", "error": "..."}`` for each refused message.

Nothing on this event loop may wait: it receives every page's joystick input,
so the state push serves only what ``Runtime.state`` holds in memory (no
round trip to the view process; its figures are at ``/api/loop-stats``).

A malformed, unknown, out-of-range or non-driver message is refused with an
error reply and logged as an ``input_rejected`` event (at most one event per
second per page, with a count); it never moves the arm. A message larger than
the configured limit closes the connection (code 1009); so does a page sending
more messages a second than ``ws_max_messages_per_s`` (code 1008, logged): its
input is dropped, so the arm stops as on stale input.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
import uuid
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from backend.api.access import websocket_allowed
from backend.api.limits import MessageRate
from backend.inputs.hub import NotDriverError
from backend.inputs.state import InvalidInputError
from backend.runtime import Runtime
from backend.vocabulary import EventKind

log = logging.getLogger(__name__)

router = APIRouter()

STATE_PUSH_PERIOD_S = 0.1


class _Rejections:
    """Rate-limits ``input_rejected`` events for one page: one per second, with a count."""

    def __init__(self, runtime: Runtime, client: str) -> None:
        self.runtime = runtime
        self.client = client
        self.pending = 0
        self.last_error = ""
        self.last_logged = -1e9

    def add(self, error: str) -> None:
        self.pending += 1
        self.last_error = error
        now = time.monotonic()
        if now - self.last_logged >= 1.0:
            self.flush()
            self.last_logged = now

    def flush(self) -> None:
        if self.pending:
            self.runtime.service.store.add_event(
                EventKind.INPUT_REJECTED,
                trial_id=self.runtime.service.current_trial_id,
                t=self.runtime.service.clock.now(),
                detail={"client": self.client, "count": self.pending, "error": self.last_error},
            )
            self.pending = 0


@router.websocket("/ws/input")
async def input_socket(websocket: WebSocket) -> None:
    """One page's input connection (see the module docstring for the protocol)."""
    runtime: Runtime = websocket.app.state.runtime
    hub = runtime.service.hub
    max_bytes = runtime.settings.ws_max_message_bytes
    rate = MessageRate(runtime.settings.ws_max_messages_per_s)
    client = websocket.query_params.get("name", "page") + "-" + uuid.uuid4().hex[:8]
    if not websocket_allowed(websocket):
        await websocket.close(code=1008, reason="log in with the experimenter's secret")
        return
    await websocket.accept()
    hub.connect(client)
    rejections = _Rejections(runtime, client)
    last_lease: tuple[bool, str | None] | None = None

    async def send_lease() -> None:
        nonlocal last_lease
        lease = (hub.driver == client, hub.driver)
        if lease != last_lease:
            last_lease = lease
            await websocket.send_json(
                {"type": "lease", "driver": lease[0], "holder": lease[1], "you": client}
            )

    async def push_state() -> None:
        while True:
            await send_lease()
            await websocket.send_text(json.dumps({"type": "state", **runtime.state()}))
            await asyncio.sleep(STATE_PUSH_PERIOD_S)

    pusher = asyncio.create_task(push_state())
    try:
        while True:
            message = await websocket.receive()
            t_received = runtime.service.clock.now()  # the earliest point: before any parsing
            if message["type"] == "websocket.disconnect":
                break
            if not rate.allow():
                too_fast = f"more than {rate.rate_per_s:g} messages a second: disconnected"
                rejections.add(too_fast)
                rejections.flush()
                log.warning("input page %s closed: %s", client, too_fast)
                await websocket.close(code=1008, reason="too many messages")
                break
            text = message.get("text")
            if text is None:
                raw = message.get("bytes") or b""
                if len(raw) > max_bytes:
                    rejections.add(f"message of {len(raw)} bytes exceeds {max_bytes}")
                    await websocket.close(code=1009)
                    break
                text = raw.decode("utf-8", errors="replace")
            if len(text.encode()) > max_bytes:
                rejections.add(f"message of {len(text.encode())} bytes exceeds {max_bytes}")
                await websocket.close(code=1009, reason="message too big")
                break
            error = _handle(runtime, client, text, t_received)
            if error is not None:
                rejections.add(error)
                await websocket.send_json({"type": "error", "error": error})
            else:
                await send_lease()
    except WebSocketDisconnect:
        pass
    finally:
        pusher.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await pusher
        rejections.flush()
        hub.disconnect(client)


def _handle(  # noqa: PLR0911
    runtime: Runtime, client: str, text: str, t_received: float
) -> str | None:
    """Apply one message read at ``t_received`` (loop clock, s); return an error text
    when it is refused."""
    hub = runtime.service.hub
    try:
        message: Any = json.loads(text)
    except json.JSONDecodeError as exc:
        return f"not JSON: {exc.msg}"
    if not isinstance(message, dict):
        return "a message must be a JSON object"
    kind = message.pop("type", None)
    try:
        if kind == "input":
            hub.put(client, message, t_read=t_received)
        elif kind == "claim":
            force = message.pop("force", False)
            if message or not isinstance(force, bool):
                return "claim takes only a boolean 'force'"
            if not hub.claim(client, force=force):
                return f"the lease is held by {hub.driver}; ask the experimenter"
        elif kind == "release":
            if message:
                return "release takes no fields"
            hub.release(client)
        else:
            return f"unknown message type {kind!r} (expected input, claim or release)"
    except (InvalidInputError, NotDriverError) as exc:
        return str(exc)
    return None
