"""One stick step through the service, time-stamped at each stage on the loop's clock.

The latency test (``soalab bench latency``, the panel's "Latency test") moves the
stick from rest to a deflection and follows that one input through the service:
when its source read it, when it reached the service, the first tick that used
it, when that tick's command went to the robot, and the first tick at which the
robot's measured TCP velocity had responded. :class:`StepProbe` is a tick
listener that takes these stamps; what happens after the robot (the display's
page holding the moved pose, its first drawn frame) is stamped in the page.

A step is *used* at the first tick after :meth:`StepProbe.arm` whose input has
a stick deflection and is fresh; the robot has *responded* at the first later
tick whose measured TCP velocity along the command sent reaches
``RESPONSE_FRACTION`` of that command's speed.

:func:`latency_figures` turns the steps' stamps into the report: p50, p95 and
max per stage (:data:`STAGES`), end to end and to the drawn frame.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.control.sample import FloatArray, Sample
from backend.inputs.state import InputState

#: The share of the commanded TCP speed the measured velocity must reach to count as a response.
RESPONSE_FRACTION = 0.2
#: The smallest stick deflection taken as the step (the rest is exactly zero).
STEP_THRESHOLD = 0.05

#: A step's stamps in the order they happen (s, one clock): the source read the input,
#: the service received it, the loop used it, its command was sent, the robot's measured
#: velocity responded, the display's page held the moved pose, the page drew it.
STAMPS: tuple[str, ...] = ("read", "received", "used", "sent", "responds", "display", "drawn")
#: The stages: (name, the stamp it starts at, the stamp it ends at), in order.
STAGES: tuple[tuple[str, str, str], ...] = (
    ("input_read_to_received", "read", "received"),
    ("received_to_used", "received", "used"),
    ("used_to_sent", "used", "sent"),
    ("sent_to_robot_responds", "sent", "responds"),
    ("robot_responds_to_display_holds", "responds", "display"),
    ("display_holds_to_drawn", "display", "drawn"),
)


def summary_ms(durations_s: Sequence[float]) -> dict[str, float | None]:
    """p50, p95 and max (ms, 2 decimals) of the finite ``durations_s`` (s); None for each
    when there is none (a stage no step reached)."""
    arr = np.asarray([d for d in durations_s if math.isfinite(d)], dtype=float) * 1e3
    if not arr.size:
        return {"p50": None, "p95": None, "max": None}
    return {
        "p50": round(float(np.percentile(arr, 50)), 2),
        "p95": round(float(np.percentile(arr, 95)), 2),
        "max": round(float(arr.max()), 2),
    }


def latency_figures(
    robot: str, input_name: str, steps: Sequence[Mapping[str, float]], **extra: Any
) -> dict[str, Any]:
    """The report of ``steps``, each a mapping of :data:`STAMPS` to seconds (NaN or absent:
    not seen): ``robot``, ``input``, ``steps``, ``end_to_end_ms`` (read -> the display's
    page holds the moved pose), ``drawn_ms`` (read -> drawn), ``stages_ms`` (each of
    :data:`STAGES`), then ``extra``. A step missing a stamp counts in no figure needing it.
    """
    unknown = {k for s in steps for k in s} - set(STAMPS)
    if unknown:
        raise ValueError(f"unknown stamps {sorted(unknown)}; expected some of {list(STAMPS)}")
    nan = math.nan

    def spans(start: str, end: str) -> list[float]:
        return [s.get(end, nan) - s.get(start, nan) for s in steps]

    return {
        "robot": robot,
        "input": input_name,
        "steps": len(steps),
        "end_to_end_ms": summary_ms(spans("read", "display")),
        "drawn_ms": summary_ms(spans("read", "drawn")),
        "stages_ms": {name: summary_ms(spans(start, end)) for name, start, end in STAGES},
        **extra,
    }


@dataclass(frozen=True, slots=True)
class StepStamps:
    """One step's stamps, in seconds on the loop's clock.

    ``t_source_read`` is the input's ``t_read`` (the server devices: the
    kernel's event time; a page: the moment its message was read off the
    socket), ``t_hub_received`` when the hub took it, ``t_used`` the tick that
    first used it, ``t_sent`` when that tick's command had gone to the robot,
    ``t_robot_responds`` the tick whose measured velocity showed the response.
    ``v_sent_base_m_s`` (3,) is the command sent at ``t_used``.
    """

    t_source_read: float
    t_hub_received: float
    t_used: float
    t_sent: float
    t_robot_responds: float
    v_sent_base_m_s: FloatArray


class StepProbe:
    """A tick listener stamping one armed step at a time (thread-safe between arm and wait).

    ``latest_receipt`` is the hub's (:meth:`InputHub.latest_receipt`), ``now``
    the loop's clock. Add :meth:`on_tick` with ``ControlService.add_tick_listener``.
    """

    def __init__(
        self,
        latest_receipt: Callable[[], tuple[InputState | None, float]],
        now: Callable[[], float],
    ) -> None:
        self._latest_receipt = latest_receipt
        self._now = now
        self._lock = threading.Lock()
        self._armed = False
        self._done = threading.Event()
        self._used: tuple[float, float, float, float, FloatArray] | None = None
        self._result: StepStamps | None = None

    def arm(self) -> None:
        """Watch for the next step (the stick must be at rest now)."""
        with self._lock:
            self._used = None
            self._result = None
            self._done.clear()
            self._armed = True

    def wait(self, timeout_s: float) -> StepStamps | None:
        """The armed step's stamps once the robot responded; None after ``timeout_s``."""
        if not self._done.wait(timeout_s):
            with self._lock:
                self._armed = False
            return None
        with self._lock:
            return self._result

    def on_tick(self, s: Sample) -> None:
        """(The control thread.) Stamp the step's use, its command and the robot's response."""
        if not self._armed:
            return
        with self._lock:
            if not self._armed:
                return
            if self._used is None:
                self._maybe_used(s)
            else:
                self._maybe_responded(s)

    def _maybe_used(self, s: Sample) -> None:
        deflected = max(abs(s.joy_x), abs(s.joy_y), abs(s.joy_twist)) >= STEP_THRESHOLD
        speed = float(np.linalg.norm(s.v_sent))
        if not deflected or s.stale_input or not math.isfinite(s.input_age) or speed <= 0.0:
            return
        t_sent = self._now()  # the listeners run once the tick's command has gone
        t_read = s.t - s.input_age
        state, t_hub = self._latest_receipt()
        if state is None or not math.isclose(state.t_read, t_read, abs_tol=1e-6):
            t_hub = math.nan  # a newer input arrived meanwhile: this one's receipt is gone
        self._used = (t_read, t_hub, s.t, t_sent, np.array(s.v_sent, dtype=float))

    def _maybe_responded(self, s: Sample) -> None:
        assert self._used is not None
        t_read, t_hub, t_used, t_sent, v_sent = self._used
        speed = float(np.linalg.norm(v_sent))
        along = float(np.dot(s.v_measured, v_sent)) / speed
        if not along >= RESPONSE_FRACTION * speed:
            return
        self._result = StepStamps(t_read, t_hub, t_used, t_sent, s.t, v_sent)
        self._armed = False
        self._done.set()
