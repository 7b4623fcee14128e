"""Input from browser pages: the newest input of the one page that holds the driving lease.

Any number of pages may connect; one at a time drives (holds the lease), the
others watch. The first page to connect gets the lease; when the driver
leaves, the lease is free for the next page that asks. The experimenter can
take the lease over at any time (``claim(..., force=True)``). Every input is
validated and stamped with the loop clock's time of receipt; an input from a
page that does not hold the lease is refused and changes nothing.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from typing import Any

from backend.inputs.state import InputState, InvalidInputError

#: Fields a page may send in one input message, and their types.
INPUT_FIELDS: dict[str, tuple[type, ...]] = {
    "x": (int, float),
    "y": (int, float),
    "twist": (int, float),
    "grasp": (bool,),
    "alpha": (int, float),
}


class NotDriverError(RuntimeError):
    """A page that does not hold the driving lease sent input."""


def parse_input(fields: Mapping[str, Any], t_read: float) -> InputState:
    """Build an ``InputState`` from a page's message, refusing anything unexpected.

    All of ``INPUT_FIELDS`` are required; unknown fields, wrong types and values
    out of range raise ``InvalidInputError`` naming the field.
    """
    unknown = sorted(set(fields) - set(INPUT_FIELDS))
    if unknown:
        raise InvalidInputError(f"unknown input field(s): {', '.join(unknown)}")
    missing = sorted(set(INPUT_FIELDS) - set(fields))
    if missing:
        raise InvalidInputError(f"missing input field(s): {', '.join(missing)}")
    for name, types in INPUT_FIELDS.items():
        value = fields[name]
        if not isinstance(value, types) or (bool not in types and isinstance(value, bool)):
            raise InvalidInputError(f"{name} must be {types[-1].__name__}, got {value!r}")
    return InputState(
        x=float(fields["x"]),
        y=float(fields["y"]),
        twist=float(fields["twist"]),
        grasp=bool(fields["grasp"]),
        alpha=float(fields["alpha"]),
        t_read=t_read,
    )


class InputHub:
    """The driving lease and the driver's newest input (thread-safe; an ``InputSource``).

    ``now`` is the loop clock, used to stamp each input at receipt.
    ``on_lease_change(old, new, reason)`` is called whenever the driver changes.
    """

    def __init__(
        self,
        now: Callable[[], float],
        on_lease_change: Callable[[str | None, str | None, str], None] | None = None,
    ) -> None:
        self._now = now
        self._on_lease_change = on_lease_change
        self._lock = threading.Lock()
        self._clients: set[str] = set()
        self._driver: str | None = None
        self._latest: InputState | None = None

    @property
    def driver(self) -> str | None:
        """The client id holding the lease, if any."""
        return self._driver

    @property
    def clients(self) -> frozenset[str]:
        """Connected client ids."""
        with self._lock:
            return frozenset(self._clients)

    def connect(self, client: str) -> bool:
        """Register ``client``; it gets the lease when nobody holds it; returns if it drives."""
        with self._lock:
            self._clients.add(client)
            if self._driver is None:
                self._set_driver(client, "connected")
            return self._driver == client

    def disconnect(self, client: str) -> None:
        """Forget ``client``; if it drove, the lease is free and its input is dropped."""
        with self._lock:
            self._clients.discard(client)
            if self._driver == client:
                self._latest = None
                self._set_driver(None, "driver left")

    def claim(self, client: str, *, force: bool = False) -> bool:
        """Ask for the lease: granted when free, or always with ``force`` (the experimenter)."""
        with self._lock:
            if client not in self._clients:
                self._clients.add(client)
            if self._driver is None or force:
                if self._driver != client:
                    self._latest = None
                    self._set_driver(client, "taken over" if force else "claimed")
                return True
            return self._driver == client

    def release(self, client: str) -> None:
        """Give the lease up (no-op when ``client`` does not hold it)."""
        with self._lock:
            if self._driver == client:
                self._latest = None
                self._set_driver(None, "released")

    def put(self, client: str, fields: Mapping[str, Any]) -> InputState:
        """Take one input message from ``client``; returns the stamped state.

        Raises ``NotDriverError`` when ``client`` does not hold the lease and
        ``InvalidInputError`` for a malformed message; neither changes anything.
        """
        t_read = self._now()
        state = parse_input(fields, t_read)
        with self._lock:
            if self._driver != client:
                raise NotDriverError(
                    f"client {client!r} does not hold the driving lease "
                    f"(held by {self._driver!r}); claim it first"
                )
            self._latest = state
        return state

    def read(self, now: float) -> InputState | None:
        """The driver's newest input (the loop judges its age)."""
        return self._latest

    def _set_driver(self, client: str | None, reason: str) -> None:
        old, self._driver = self._driver, client
        if old != client and self._on_lease_change is not None:
            self._on_lease_change(old, client, reason)
