"""Where the control service's trial stands: idle, armed, running or e-stopped.

One :class:`TrialStateMachine` per service, changed only on the control thread
(other threads read ``state``, ``armed`` and ``running``: each is one attribute
read). Every change is one of six transitions, each allowed from a fixed set of
states (:data:`ALLOWED_FROM`)::

    idle ──arm──▶ armed ──start──▶ running ──end──▶ idle
    idle ─────────start──────────▶ running
    armed ──disarm──▶ idle          armed ──arm──▶ armed (the armed trial replaced)
    idle, armed ──engage_estop──▶ estop ──release_estop──▶ armed (one is armed) or idle

A running trial is ended before the e-stop is engaged (the service ends it as
aborted), so ``estop`` never holds one; an armed trial stays armed under the
e-stop, and may be re-armed or disarmed there. A transition from any other
state raises :class:`TrialTransitionError`, which says what was expected and
what came, and changes nothing.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final, Generic, Literal, TypeVar

from backend.control.errors import ServiceError
from backend.control.sample import Sample
from backend.vocabulary import EventKind, GraspPhase

#: The request a trial was made for (the service's ``TrialSpec``).
SpecT = TypeVar("SpecT")

#: At most this many ``alpha_change`` events are kept from the armed time before a start.
PRE_START_MAX_EVENTS = 10_000
#: Grasp phases that end the grasp action (and with it the trial), as the samples hold them.
FINISHED_PHASES: Final[frozenset[str]] = frozenset(str(p) for p in GraspPhase if p.finished)

Transition = Literal["arm", "disarm", "start", "end", "engage_estop", "release_estop"]


class TrialState(StrEnum):
    """Where the service's trial stands."""

    IDLE = "idle"
    """No trial: the input is gated off, the arm holds still, nothing is recorded."""
    ARMED = "armed"
    """A trial is set up: its dial is live and its ticks kept, the arm holds still."""
    RUNNING = "running"
    """A trial runs: the participant drives, every tick is recorded."""
    ESTOP = "estop"
    """The emergency stop is engaged: no trial runs until it is released."""


#: The states each transition may start from.
ALLOWED_FROM: Final[dict[Transition, frozenset[TrialState]]] = {
    "arm": frozenset({TrialState.IDLE, TrialState.ARMED, TrialState.ESTOP}),
    "disarm": frozenset({TrialState.ARMED, TrialState.ESTOP}),
    "start": frozenset({TrialState.IDLE, TrialState.ARMED}),
    "end": frozenset({TrialState.RUNNING}),
    "engage_estop": frozenset({TrialState.IDLE, TrialState.ARMED, TrialState.ESTOP}),
    "release_estop": frozenset({TrialState.ESTOP}),
}


class TrialTransitionError(ServiceError):
    """A transition the trial's state does not allow; nothing was changed.

    ``transition`` is what was asked, ``expected`` the states it is allowed
    from, ``state`` the state it came in.
    """

    def __init__(
        self, transition: Transition, expected: frozenset[TrialState], state: TrialState, why: str
    ) -> None:
        self.transition = transition
        self.expected = expected
        self.state = state
        wanted = " or ".join(s.value for s in TrialState if s in expected)
        super().__init__(f"{why} ({transition} expects the trial {wanted}, but it is {state})")


@dataclass
class ArmedTrial(Generic[SpecT]):
    """A trial set up and waiting for its start: its dial is live and recorded."""

    spec: SpecT
    #: Who armed it (the study's session id; None for the panel's own trials).
    owner: int | None
    armed_t: float
    samples: deque[Sample]
    #: The dial's changes so far: (loop time in s, detail).
    alpha_changes: list[tuple[float, dict[str, Any]]] = field(default_factory=list)

    def note_alpha_change(self, t: float, old: float, new: float) -> None:
        """Keep the dial's change at loop time ``t`` (s), up to ``PRE_START_MAX_EVENTS``."""
        if len(self.alpha_changes) < PRE_START_MAX_EVENTS:
            self.alpha_changes.append((t, {"from": old, "to": new}))


@dataclass
class RunningTrial(Generic[SpecT]):
    """A trial in progress: its row's id, its request, and its running figures."""

    trial_id: int
    spec: SpecT
    started_t: float
    #: The loop's missed-tick count when the trial started.
    missed_at_start: int = 0
    theta_sum: float = 0.0
    theta_n: int = 0
    #: Samples handed to the trial's recorder (the trial proper).
    samples: int = 0

    def add_theta_d(self, theta_d_rad: float) -> None:
        """Count one tick's disagreement angle into the trial's mean (NaN: not counted)."""
        if not math.isnan(theta_d_rad):
            self.theta_sum += theta_d_rad
            self.theta_n += 1

    @property
    def theta_d_mean_rad(self) -> float | None:
        """The mean disagreement angle so far (rad), None before the first counted tick."""
        return self.theta_sum / self.theta_n if self.theta_n else None


def tick_events(prev: Sample, s: Sample) -> list[tuple[EventKind, dict[str, Any]]]:
    """What a running trial records of tick ``s`` against the tick before: (kind, detail).

    A change of alpha, of the grasp button, of the input's staleness, of the grasp's
    phase (its end as ``grasp_result``). Cheap: the control thread calls it every tick.
    """
    events: list[tuple[EventKind, dict[str, Any]]] = []
    if s.alpha != prev.alpha:
        events.append((EventKind.ALPHA_CHANGE, {"from": prev.alpha, "to": s.alpha}))
    if s.grasp_button != prev.grasp_button:
        events.append((EventKind.BUTTON, {"button": "grasp", "pressed": s.grasp_button}))
    if s.stale_input != prev.stale_input:
        age = s.input_age if math.isfinite(s.input_age) else None
        events.append((EventKind.STALE_INPUT, {"stale": s.stale_input, "input_age_s": age}))
    if s.grasp_phase != prev.grasp_phase:
        finished = s.grasp_phase in FINISHED_PHASES
        kind = EventKind.GRASP_RESULT if finished else EventKind.GRASP_PHASE
        events.append((kind, {"phase": s.grasp_phase}))
    return events


class TrialStateMachine(Generic[SpecT]):
    """The trial's state and the trial it is about (armed, running), changed by transitions."""

    def __init__(self) -> None:
        self._state = TrialState.IDLE
        self._armed: ArmedTrial[SpecT] | None = None
        self._running: RunningTrial[SpecT] | None = None

    @property
    def state(self) -> TrialState:
        """Where the trial stands now."""
        return self._state

    @property
    def armed(self) -> ArmedTrial[SpecT] | None:
        """The armed trial (in ``armed``, or kept under the e-stop), if any."""
        return self._armed

    @property
    def running(self) -> RunningTrial[SpecT] | None:
        """The running trial (only in ``running``), if any."""
        return self._running

    def arm(self, armed: ArmedTrial[SpecT]) -> None:
        """Arm ``armed`` (replacing an armed trial); under the e-stop it waits there."""
        self.require("arm")
        self._armed = armed
        if self._state is not TrialState.ESTOP:
            self._state = TrialState.ARMED

    def disarm(self) -> ArmedTrial[SpecT]:
        """Forget the armed trial; returns it."""
        self.require("disarm")
        armed = self._armed
        assert armed is not None
        self._armed = None
        if self._state is TrialState.ARMED:
            self._state = TrialState.IDLE
        return armed

    def start(self, running: RunningTrial[SpecT]) -> ArmedTrial[SpecT] | None:
        """Start ``running``; returns the armed trial it replaces (None if none was armed)."""
        self.require("start")
        armed, self._armed = self._armed, None
        self._running = running
        self._state = TrialState.RUNNING
        return armed

    def end(self) -> RunningTrial[SpecT]:
        """End the running trial; returns it."""
        self.require("end")
        running = self._running
        assert running is not None
        self._running = None
        self._state = TrialState.IDLE
        return running

    def engage_estop(self) -> None:
        """Enter the e-stop (idempotent); an armed trial stays armed under it."""
        self.require("engage_estop")
        self._state = TrialState.ESTOP

    def release_estop(self) -> None:
        """Leave the e-stop: back to ``armed`` if a trial is armed, else ``idle``."""
        self.require("release_estop")
        self._state = TrialState.IDLE if self._armed is None else TrialState.ARMED

    # --- guards ------------------------------------------------------------------------

    def allows(self, transition: Transition) -> bool:
        """Whether ``transition`` is allowed now."""
        if transition == "disarm" and self._armed is None:
            return False
        return self._state in ALLOWED_FROM[transition]

    def require(self, transition: Transition) -> None:
        """Raise :class:`TrialTransitionError` unless ``transition`` is allowed now.

        For a caller that has work to do before the transition: check first, so that
        a refusal changes nothing.
        """
        if not self.allows(transition):
            raise TrialTransitionError(
                transition, ALLOWED_FROM[transition], self._state, self._why_not(transition)
            )

    def _why_not(self, transition: Transition) -> str:
        running = self._running
        trial = "a trial" if running is None else f"trial {running.trial_id}"
        if transition == "start" and self._state is TrialState.ESTOP:
            return "the emergency stop is engaged; release it first"
        return {
            "start": f"{trial} is still running; stop it before starting another",
            "arm": f"{trial} is running; it cannot be armed",
            "engage_estop": f"{trial} is running; end it first",
            "disarm": "no trial is armed",
            "end": "no trial is running",
            "release_estop": "the emergency stop is not engaged",
        }[transition]
