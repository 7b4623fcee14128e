"""What an input device reports at one instant, and the interface every source honours."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Protocol


class InvalidInputError(ValueError):
    """An input value outside its range or not finite; the message names the field."""


@dataclass(frozen=True, slots=True)
class InputState:
    """The participant's input at one instant.

    Joystick axes follow the participant's view of the stick, each in [-1, 1]:
    ``x`` is left/right (right positive), ``y`` forward/back (pushing away
    from the participant positive), ``twist`` the rotation about the stick's
    own axis (positive raises the TCP). ``grasp`` is the
    grasp button, ``alpha`` the dial in [0, 1]. ``t_read`` is when the input
    was read, in seconds on the control loop's clock.

    Construction validates every field: an invalid ``InputState`` cannot exist,
    so the loop never acts on one.
    """

    x: float
    y: float
    twist: float
    grasp: bool
    alpha: float
    t_read: float

    def __post_init__(self) -> None:
        problem = input_problem(self)
        if problem is not None:
            raise InvalidInputError(problem)


def input_problem(state: object) -> str | None:
    """Why ``state`` is not a valid ``InputState`` (a sentence naming the field), or None.

    Construction runs this, so an ``InputState`` made the ordinary way is always
    valid; the control loop runs it again on each *new* object a source hands
    it (not on every tick), because a source can return anything: an object
    of another type, or an ``InputState`` built around its constructor (by
    ``copy``, ``pickle`` or ``object.__new__``) with a NaN in it.
    """
    if not isinstance(state, InputState):
        return f"input must be an InputState, got {type(state).__name__}"
    for name in ("x", "y", "twist"):
        value = getattr(state, name, None)
        if isinstance(value, bool) or not (
            isinstance(value, (int, float)) and -1.0 <= value <= 1.0
        ):
            return f"joystick axis {name} must be in [-1, 1], got {value!r}"
    alpha = getattr(state, "alpha", None)
    if isinstance(alpha, bool) or not (isinstance(alpha, (int, float)) and 0.0 <= alpha <= 1.0):
        return f"dial alpha must be in [0, 1], got {alpha!r}"
    grasp = getattr(state, "grasp", None)
    if not isinstance(grasp, bool):
        return f"grasp must be a boolean, got {grasp!r}"
    t_read = getattr(state, "t_read", None)
    if isinstance(t_read, bool) or not (isinstance(t_read, (int, float)) and math.isfinite(t_read)):
        return f"t_read must be a finite time in s, got {t_read!r}"
    return None


class InputSource(Protocol):
    """Anything the control loop can sample for the participant's newest input."""

    def read(self, now: float) -> InputState | None:
        """The newest input at loop time ``now`` (s), or None when there has been none."""
        ...


class LatestInput:
    """A thread-safe mailbox holding the newest ``InputState``.

    Producers on other threads (a WebSocket handler, a keyboard listener) call
    ``put``; the control loop calls ``read``, which never blocks for longer
    than a reference swap.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: InputState | None = None

    def put(self, state: InputState) -> None:
        """Replace the newest input with ``state``."""
        with self._lock:
            self._latest = state

    def read(self, now: float) -> InputState | None:
        """The newest input, whatever its age (the loop judges staleness)."""
        return self._latest
