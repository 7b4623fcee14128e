"""The keyboard as a joystick and dial: arrows or WASD for x/y, Q/E for z, space, [ and ].

A fallback for pilots and demos without a joystick. Keys are named as the
browser's ``KeyboardEvent.key`` names them (``"ArrowUp"``, ``"w"``, ``" "``,
``"["``), so the same mapping serves a page and a terminal.
"""

from __future__ import annotations

import threading

from backend.inputs.state import InputState

#: key -> (axis, value); several keys may drive one axis, opposite keys cancel.
AXIS_KEYS: dict[str, tuple[str, float]] = {
    "ArrowUp": ("y", 1.0),
    "w": ("y", 1.0),
    "ArrowDown": ("y", -1.0),
    "s": ("y", -1.0),
    "ArrowLeft": ("x", -1.0),
    "a": ("x", -1.0),
    "ArrowRight": ("x", 1.0),
    "d": ("x", 1.0),
    "q": ("twist", 1.0),
    "e": ("twist", -1.0),
}
GRASP_KEY = " "
ALPHA_DOWN_KEY = "["
ALPHA_UP_KEY = "]"
#: How much one press of [ or ] changes alpha.
ALPHA_STEP = 0.05


class KeyboardInput:
    """An ``InputSource`` fed by key-down and key-up events (thread-safe).

    Held keys deflect their axis fully; ``[`` and ``]`` step the dial by
    ``ALPHA_STEP`` per press, clamped to [0, 1]. Every event stamps the state
    with its time, and so does ``refresh`` (call it at the keyboard's repeat
    rate while keys are held): a keyboard that stops reporting goes stale like
    any other source.
    """

    def __init__(self, *, alpha: float = 0.5) -> None:
        self._lock = threading.Lock()
        self._held: set[str] = set()
        self._alpha = alpha
        self._state: InputState | None = None

    def key_down(self, key: str, t: float) -> None:
        """Key ``key`` went down at loop time ``t`` (s)."""
        key = key.lower() if len(key) == 1 else key
        with self._lock:
            if key == ALPHA_UP_KEY:
                self._alpha = min(1.0, round(self._alpha + ALPHA_STEP, 6))
            elif key == ALPHA_DOWN_KEY:
                self._alpha = max(0.0, round(self._alpha - ALPHA_STEP, 6))
            else:
                self._held.add(key)
            self._state = self._compose(t)

    def key_up(self, key: str, t: float) -> None:
        """Key ``key`` went up at loop time ``t`` (s)."""
        key = key.lower() if len(key) == 1 else key
        with self._lock:
            self._held.discard(key)
            self._state = self._compose(t)

    def reset_dial(self, alpha: float, t: float) -> None:
        """Put the dial at ``alpha`` (a trial is armed) at loop time ``t`` (s): it is relative."""
        with self._lock:
            self._alpha = min(1.0, max(0.0, float(alpha)))
            if self._state is not None:
                self._state = self._compose(t)

    def refresh(self, t: float) -> None:
        """Re-stamp the current key state at time ``t`` (s), as a held key's repeat does."""
        with self._lock:
            self._state = self._compose(t)

    def read(self, now: float) -> InputState | None:
        """The newest keyboard state, or None before the first event."""
        return self._state

    def _compose(self, t: float) -> InputState:
        axes = {"x": 0.0, "y": 0.0, "twist": 0.0}
        for key in self._held:
            if key in AXIS_KEYS:
                axis, value = AXIS_KEYS[key]
                axes[axis] += value
        return InputState(
            x=max(-1.0, min(1.0, axes["x"])),
            y=max(-1.0, min(1.0, axes["y"])),
            twist=max(-1.0, min(1.0, axes["twist"])),
            grasp=GRASP_KEY in self._held,
            alpha=self._alpha,
            t_read=t,
        )
