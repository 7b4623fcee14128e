"""An adversarial input source: a seeded stream of the worst a participant or a page can send.

It attacks the safety envelope, not the task. Time is cut into segments, each
of one kind, drawn at random (the seed fixes all of it):

``wall``     full deflection towards one of the 26 faces, edges and corners of the
             workspace box, held long enough to reach it and push against it
``jitter``   every axis and the dial drawn anew at every tick
``flip``     full deflection whose sign flips every few ticks
``dial``     full deflection while the dial jumps between 0 and 1
``mash``     the grasp button toggled every few ticks, the stick deflected
``stale``    the source stops: it keeps returning its last input with the old
             time stamp, or returns None
``future``   inputs stamped up to seconds in the future
``invalid``  objects that are not valid ``InputState``s: another type with a NaN
             axis, a dict, a string, an ``InputState`` built around its
             constructor with NaN, inf or out-of-range values

``read(now)`` advances to loop time ``now`` (s); call it once per tick with
non-decreasing times, as the loop does. ``segment`` names the current kind (the
bench attributes each violation to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from backend.inputs.state import InputState

#: Every kind of segment, in the order of the module docstring.
SEGMENT_KINDS: Final = ("wall", "jitter", "flip", "dial", "mash", "stale", "future", "invalid")

#: Segment durations (s) by kind: walls long enough to cross the box at v_max and push.
_DURATION_S: Final = {
    "wall": (1.0, 5.0),
    "jitter": (0.2, 1.5),
    "flip": (0.3, 2.0),
    "dial": (0.3, 2.0),
    "mash": (0.3, 2.5),
    "stale": (0.12, 0.6),
    "future": (0.05, 0.5),
    "invalid": (0.05, 0.5),
}


@dataclass(slots=True)
class NotAnInputState:
    """Looks like an ``InputState`` to duck typing, but is another type (and unchecked)."""

    x: float
    y: float
    twist: float
    grasp: bool
    alpha: float
    t_read: float


def unchecked_input_state(
    x: float, y: float, twist: float, grasp: Any, alpha: float, t_read: float
) -> InputState:
    """An ``InputState`` built around its validating constructor (as ``pickle`` could).

    For tests of the loop's own check: the values are not validated.
    """
    state = object.__new__(InputState)
    for name, value in (
        ("x", x),
        ("y", y),
        ("twist", twist),
        ("grasp", grasp),
        ("alpha", alpha),
        ("t_read", t_read),
    ):
        object.__setattr__(state, name, value)
    return state


class AdversarialInput:
    """A seeded ``InputSource`` of hostile inputs (see the module docstring).

    ``kinds`` restricts the segment kinds drawn; ``period_s`` is the loop's tick
    (the source updates at every tick, or at a browser's 60 Hz, per segment).
    ``read`` returns whatever the segment calls for: an ``InputState``, None, or
    an object of another type, hence its ``Any``.
    """

    def __init__(
        self,
        seed: int,
        *,
        kinds: tuple[str, ...] = SEGMENT_KINDS,
        period_s: float = 0.002,
        start_t: float = 0.0,
    ) -> None:
        unknown = sorted(set(kinds) - set(SEGMENT_KINDS))
        if unknown or not kinds:
            raise ValueError(f"unknown or no segment kinds: {unknown or kinds}")
        self.kinds = tuple(kinds)
        self.period_s = period_s
        self._rng = np.random.default_rng(seed)
        self._last: Any = None
        self.segment = ""
        #: Segments started so far, by kind.
        self.counts: dict[str, int] = dict.fromkeys(SEGMENT_KINDS, 0)
        self._seg_end = start_t
        self._next_update = start_t
        self._update_s = period_s
        self._dir = (0.0, 0.0, 0.0)
        self._alpha = 0.0
        self._grasp = False
        self._every = 1
        self._ticks = 0

    # -- segments ----------------------------------------------------------------------

    def _direction(self) -> tuple[float, float, float]:
        """Full deflection towards one of the box's 26 faces, edges and corners."""
        while True:
            d = self._rng.integers(-1, 2, size=3)
            if d.any():
                return float(d[0]), float(d[1]), float(d[2])

    def _alpha_draw(self) -> float:
        """Mostly 0 (the user alone drives into the walls), else 1 or anything between."""
        r = self._rng.random()
        return 0.0 if r < 0.6 else 1.0 if r < 0.7 else float(self._rng.random())

    def _start_segment(self, now: float) -> None:
        rng = self._rng
        kind = self.kinds[int(rng.integers(len(self.kinds)))]
        self.segment = kind
        self.counts[kind] += 1
        lo, hi = _DURATION_S[kind]
        self._seg_end = now + float(rng.uniform(lo, hi))
        # A person's page sends at its frame rate; a joystick at every tick.
        self._update_s = self.period_s if rng.random() < 0.7 else 1.0 / 60.0
        self._next_update = now
        self._dir = self._direction()
        self._alpha = self._alpha_draw()
        self._grasp = False
        self._every = int(rng.integers(1, 60 if kind in ("flip", "dial") else 11))
        self._ticks = 0

    # -- the source --------------------------------------------------------------------

    def read(self, now: float) -> Any:
        """The input at loop time ``now`` (s): see the segment kinds."""
        if now >= self._seg_end:
            self._start_segment(now)
        kind = self.segment
        if kind == "stale":
            if self._ticks == 0 and self._rng.random() < 0.3:
                self._last = None  # the page left: no input at all
            self._ticks += 1
            return self._last
        if now < self._next_update:
            return self._last
        self._next_update = now + self._update_s - 1e-9
        self._ticks += 1
        out = self._make(kind, now)
        self._last = out
        return out

    def _make(self, kind: str, now: float) -> Any:
        rng = self._rng
        x, y, tw = self._dir
        alpha, grasp, t_read = self._alpha, False, now
        if kind == "jitter":
            x, y, tw = (float(v) for v in rng.uniform(-1.0, 1.0, size=3))
            alpha = float(rng.random())
            grasp = bool(rng.random() < 0.02)
        elif kind == "flip":
            if self._ticks % self._every == 0:
                self._dir = (-x, -y, -tw)
                x, y, tw = self._dir
        elif kind == "dial":
            if self._ticks % self._every == 0:
                self._alpha = 1.0 - round(self._alpha)
            alpha = self._alpha
        elif kind == "mash":
            if self._ticks % self._every == 0:
                self._grasp = not self._grasp
            grasp = self._grasp
        elif kind == "future":
            t_read = now + float(rng.choice((0.001, 0.05, 0.2, 5.0))) * float(rng.random())
            t_read = max(t_read, math.nextafter(now, math.inf))
            grasp = bool(rng.random() < 0.1)
        elif kind == "invalid":
            return self._invalid(now)
        return InputState(x=x, y=y, twist=tw, grasp=grasp, alpha=alpha, t_read=t_read)

    def _invalid(self, now: float) -> Any:
        rng = self._rng
        bad = float(rng.choice((math.nan, math.inf, -math.inf, 1.5, -7.0)))
        x, y, tw = self._dir
        pick = int(rng.integers(6))
        if pick == 0:
            return NotAnInputState(math.nan, y, tw, True, 0.0, now)
        if pick == 1:
            return {"x": x, "y": y, "twist": tw, "grasp": True, "alpha": 0.0, "t_read": now}
        if pick == 2:
            return "x=1 y=1 twist=1"
        if pick == 3:
            return unchecked_input_state(bad, bad, bad, True, 0.0, now)
        if pick == 4:
            return unchecked_input_state(x, y, tw, "yes", bad, now)
        return unchecked_input_state(x, y, tw, False, 0.0, bad)
