"""Input from browser pages: the newest input of the one page that holds the driving lease.

Any number of pages may connect; one at a time drives (holds the lease), the
others watch. The first page to connect gets the lease; when the driver
leaves, the lease is free for the next page that asks. The experimenter can
take the lease over at any time (``claim(..., force=True)``). Every input is
validated and stamped with the loop clock's time of receipt (or, from the
server's own devices, the client ``"server devices"``, with the kernel's
event time); an input from a client that does not hold the lease is refused
and changes nothing.

The dial. A page says what kind of dial it reads (``dial``): ``"relative"``
(the keyboard's [ and ], an encoder: the page keeps alpha and steps it) or
``"absolute"`` (a throttle axis: its position *is* alpha). Every trial starts
its dial at the trial's initial alpha: ``reset_dial`` puts a relative dial
there at once (inputs still carrying an older ``dial_epoch`` than the reset's
get the reset's alpha, until the page has set its own dial there and says so
with the new epoch, which it reads from the live state); an absolute knob
cannot be set from here and must be brought there by hand (``dial_status``).
A page that sends no ``dial_epoch`` does not take part in resets: its alpha
is used as it comes.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable, Mapping
from typing import Any, Final

from backend.inputs.state import InputState, InvalidInputError

#: Fields a page may send in one input message, and their types.
INPUT_FIELDS: dict[str, tuple[type, ...]] = {
    "x": (int, float),
    "y": (int, float),
    "twist": (int, float),
    "grasp": (bool,),
    "alpha": (int, float),
}
#: Fields a page may add: the kind of dial it reads, and the newest dial reset it applied.
OPTIONAL_INPUT_FIELDS: dict[str, tuple[type, ...]] = {
    "dial": (str,),
    "dial_epoch": (int,),
}
DIAL_KINDS: Final = ("relative", "absolute")


@dataclasses.dataclass(frozen=True)
class DialStatus:
    """What the hub knows of the driver's dial.

    ``epoch`` counts the resets; ``alpha`` is where the newest reset put the
    dial. ``absolute`` is None before the driver's first input; ``reading``
    is the dial's newest value as the page read it (a relative dial that has
    not yet applied the newest reset reads its old value).
    """

    epoch: int
    alpha: float
    absolute: bool | None
    reading: float | None


class NotDriverError(RuntimeError):
    """A page that does not hold the driving lease sent input."""


def parse_input(fields: Mapping[str, Any], t_read: float) -> InputState:
    """Build an ``InputState`` from a page's message, refusing anything unexpected.

    All of ``INPUT_FIELDS`` are required, ``OPTIONAL_INPUT_FIELDS`` may be
    given (``parse_dial`` reads them); unknown fields, wrong types and values
    out of range raise ``InvalidInputError`` naming the field.
    """
    unknown = sorted(set(fields) - set(INPUT_FIELDS) - set(OPTIONAL_INPUT_FIELDS))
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


def parse_dial(fields: Mapping[str, Any]) -> tuple[bool, int | None]:
    """(is the dial absolute, the dial epoch or None) of a page's message.

    ``dial`` defaults to relative; a bad kind or epoch raises ``InvalidInputError``.
    """
    kind = fields.get("dial", "relative")
    if kind not in DIAL_KINDS:
        raise InvalidInputError(f"dial must be one of {', '.join(DIAL_KINDS)}, got {kind!r}")
    epoch = fields.get("dial_epoch")
    if epoch is not None and (isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0):
        raise InvalidInputError(f"dial_epoch must be an integer >= 0, got {epoch!r}")
    return kind == "absolute", epoch


class InputHub:
    """The driving lease and the driver's newest input (thread-safe; an ``InputSource``).

    ``now`` is the loop clock, used to stamp each input at receipt.
    ``on_lease_change(old, new, reason)`` is called whenever the driver changes,
    as is every listener added later with :meth:`add_lease_listener`.
    """

    def __init__(
        self,
        now: Callable[[], float],
        on_lease_change: Callable[[str | None, str | None, str], None] | None = None,
    ) -> None:
        self._now = now
        self._lease_listeners: tuple[Callable[[str | None, str | None, str], None], ...] = (
            () if on_lease_change is None else (on_lease_change,)
        )
        self._lock = threading.Lock()
        self._clients: set[str] = set()
        self._driver: str | None = None
        self._latest: InputState | None = None
        #: When the hub took ``_latest`` (loop clock, s): its receipt, which for a
        #: source stamping its own read time (``t_read``) comes after that read.
        self._latest_received = math.nan
        self._dial_epoch = 0
        self._dial_alpha = 0.5
        self._dial_absolute: bool | None = None
        self._dial_reading: float | None = None

    def add_lease_listener(self, listener: Callable[[str | None, str | None, str], None]) -> None:
        """Call ``listener(old, new, reason)`` too whenever the driver changes (any thread)."""
        self._lease_listeners = (*self._lease_listeners, listener)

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

    def put(
        self, client: str, fields: Mapping[str, Any], *, t_read: float | None = None
    ) -> InputState:
        """Take one input message from ``client``; returns the stamped state.

        The input is stamped with its receipt time, or with ``t_read`` (loop
        clock, s) from a source that knows when its device read it (the
        server devices: the kernel's event time); a time later than now is
        taken as now. Raises ``NotDriverError`` when ``client`` does not hold
        the lease and ``InvalidInputError`` for a malformed message; neither
        changes anything.
        """
        now = self._now()
        state = parse_input(fields, now if t_read is None else min(t_read, now))
        absolute, epoch = parse_dial(fields)
        with self._lock:
            if self._driver != client:
                raise NotDriverError(
                    f"client {client!r} does not hold the driving lease "
                    f"(held by {self._driver!r}); claim it first"
                )
            self._dial_absolute, self._dial_reading = absolute, state.alpha
            if not absolute and epoch is not None and epoch < self._dial_epoch:
                # The page has not applied the newest reset yet: its dial is where the reset
                # put it, whatever the page still reads.
                state = dataclasses.replace(state, alpha=self._dial_alpha)
            self._latest = state
            self._latest_received = now
        return state

    def latest_receipt(self) -> tuple[InputState | None, float]:
        """The driver's newest input and when the hub took it (loop clock, s; NaN: none).

        For the latency test: an input's ``t_read`` is when its source read it,
        this is when it reached the hub.
        """
        with self._lock:
            return self._latest, self._latest_received

    def drop_input(self, client: str) -> None:
        """Forget the newest input of ``client``, which keeps the lease (its device is gone).

        The loop then has no input and holds the arm still until ``client``
        sends again.
        """
        with self._lock:
            if self._driver == client:
                self._latest = None

    def reset_dial(self, alpha: float) -> int:
        """Start the dial at ``alpha`` (a trial is armed); returns the new dial epoch.

        A relative dial is there from now on (the newest input's alpha too); an
        absolute one is only asked to be (see the module docstring).
        """
        if not 0.0 <= alpha <= 1.0:
            raise InvalidInputError(f"dial alpha must be in [0, 1], got {alpha!r}")
        with self._lock:
            self._dial_epoch += 1
            self._dial_alpha = float(alpha)
            latest = self._latest
            if latest is not None and not self._dial_absolute:
                self._latest = dataclasses.replace(latest, alpha=self._dial_alpha)
            return self._dial_epoch

    def dial_status(self) -> DialStatus:
        """The driver's dial: the newest reset, its kind and reading (see ``DialStatus``)."""
        with self._lock:
            return DialStatus(
                self._dial_epoch, self._dial_alpha, self._dial_absolute, self._dial_reading
            )

    def read(self, now: float) -> InputState | None:
        """The driver's newest input (the loop judges its age)."""
        return self._latest

    def _set_driver(self, client: str | None, reason: str) -> None:
        old, self._driver = self._driver, client
        if old != client:  # the new driver's dial is not known until its first input
            self._dial_absolute = self._dial_reading = None
        if old != client:
            for listener in self._lease_listeners:
                listener(old, client, reason)
