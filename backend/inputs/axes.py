"""Raw device values to the participant's axes and dial: pure functions, no device needed.

A Linux input device reports an absolute axis as an integer between its own
``minimum`` and ``maximum``, with a ``flat`` band around the centre inside
which it is at rest (the kernel's ``input_absinfo``; the Logitech Extreme 3D
Pro: ``ABS_X``/``ABS_Y`` 0-1023, twist ``ABS_RZ`` and ``ABS_THROTTLE``
0-255). A relative encoder (Griffin PowerMate, Contour ShuttleXpress) reports
steps on ``REL_DIAL``: the PowerMate each event's steps since the last, the
ShuttleXpress's jog wheel a position counter that wraps (``modulus`` 256).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class AxisRange:
    """An absolute axis's range as the device reports it (raw units)."""

    minimum: int
    maximum: int
    flat: int = 0

    def __post_init__(self) -> None:
        if not self.maximum > self.minimum:
            raise ValueError(f"axis maximum {self.maximum} must exceed minimum {self.minimum}")
        if self.flat < 0:
            raise ValueError(f"axis flat must be >= 0, got {self.flat}")


def scale_centered(raw: int, axis: AxisRange) -> float:
    """A centred axis (a stick's x, y, twist) in [-1, 1]; 0 inside the device's flat band.

    Outside the flat band the value is rescaled so that it starts from 0 at
    the band's edge and reaches +-1 at the device's minimum and maximum (a
    value beyond them, which a badly calibrated device can report, is
    clipped).
    """
    half = (axis.maximum - axis.minimum) / 2.0
    offset = raw - (axis.minimum + half)
    flat = min(float(axis.flat), half * 0.99)
    if abs(offset) <= flat:
        return 0.0
    return math.copysign(min(1.0, (abs(offset) - flat) / (half - flat)), offset)


def scale_unit(raw: int, axis: AxisRange) -> float:
    """An absolute dial (a throttle, a potentiometer) in [0, 1]: minimum 0, maximum 1."""
    return min(1.0, max(0.0, (raw - axis.minimum) / (axis.maximum - axis.minimum)))


class EncoderDial:
    """Alpha in [0, 1] from a relative encoder's steps; ``steps_full_range`` steps span it.

    ``modulus`` None: each report is the steps since the last one (PowerMate).
    ``modulus`` m: each report is a position counter that wraps modulo m
    (ShuttleXpress jog wheel, m = 256); the step between two reports is the
    shortest way round, so a wrap from 255 to 0 is one step, not -255. The
    first report of a counter only sets where it starts.

    Wrap-safe at the ends as well: alpha stops at 0 and 1, and turning further
    is not banked (turning back moves it at once).
    """

    def __init__(
        self, steps_full_range: int, *, modulus: int | None = None, alpha: float = 0.5
    ) -> None:
        if steps_full_range < 1:
            raise ValueError(f"steps_full_range must be >= 1, got {steps_full_range}")
        if modulus is not None and modulus < 2:
            raise ValueError(f"a counter's modulus must be >= 2, got {modulus}")
        self.steps_full_range = steps_full_range
        self.modulus = modulus
        self.alpha = min(1.0, max(0.0, float(alpha)))
        self._counter: int | None = None

    def set(self, alpha: float) -> None:
        """Put the dial at ``alpha`` (a trial's initial alpha); the encoder counts from here."""
        self.alpha = min(1.0, max(0.0, float(alpha)))

    def report(self, value: int) -> float:
        """Take one ``REL_DIAL`` report; returns alpha."""
        if self.modulus is None:
            steps = value
        else:
            previous, self._counter = self._counter, value % self.modulus
            if previous is None:
                return self.alpha
            steps = (self._counter - previous) % self.modulus
            if steps > self.modulus // 2:
                steps -= self.modulus
        self.alpha = min(1.0, max(0.0, self.alpha + steps / self.steps_full_range))
        return self.alpha
