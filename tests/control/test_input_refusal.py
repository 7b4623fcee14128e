"""The loop acts only on valid ``InputState``s: anything else is no input (issue 14, case 6)."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pytest

from backend.control.loop import ControlLoop, LoopConfig, SimulatedClock
from backend.control.service import ControlService
from backend.inputs.adversarial import NotAnInputState, unchecked_input_state
from backend.inputs.state import InputState
from backend.robots.twin import TwinRobot
from backend.storage.recorder import MemoryRecorder
from sim.tasks import goal_position

PERIOD = 1.0 / 500.0


class _Script:
    """Returns ``make(t)`` at loop time ``t``: whatever the test wants a source to return."""

    def __init__(self, make: Any) -> None:
        self.make = make

    def read(self, now: float) -> Any:
        return self.make(now)


def _full(t: float) -> InputState:
    return InputState(x=0.0, y=1.0, twist=0.0, grasp=False, alpha=0.0, t_read=t)


BAD_INPUTS = {
    "another type with x = NaN": lambda t: NotAnInputState(math.nan, 1.0, 1.0, True, 0.0, t),
    "an unchecked InputState with NaN axes": lambda t: unchecked_input_state(
        math.nan, math.nan, math.nan, True, 0.0, t
    ),
    "an unchecked InputState with inf axes": lambda t: unchecked_input_state(
        math.inf, -math.inf, math.inf, False, 0.0, t
    ),
    "an unchecked InputState with a NaN dial": lambda t: unchecked_input_state(
        0.0, 1.0, 0.0, False, math.nan, t
    ),
    "a dict": lambda t: {"x": 0.0, "y": 1.0, "twist": 0.0, "grasp": True, "alpha": 0.0},
    "a string": lambda t: "y=1",
}


@pytest.mark.parametrize("make", list(BAD_INPUTS.values()), ids=list(BAD_INPUTS))
def test_anything_but_a_valid_input_state_stops_the_arm(twin_robot, make):
    """Case 6: an object with x = NaN used to drive at full speed (the deadzone gave +-1)."""
    twin_robot.reset("cylinder", "far")
    loop = ControlLoop(
        twin_robot,
        _Script(make),
        MemoryRecorder(),
        goal_position("cylinder", "far"),
        config=LoopConfig(alpha_fixed=0.0),
        clock=SimulatedClock(),
    )
    loop.run(max_ticks=200)
    samples = loop.recorder.samples  # type: ignore[attr-defined]
    assert all(s.stale_input for s in samples)
    assert all(not s.a_out.any() and not s.v_sent.any() for s in samples)
    assert all(not s.grasp_button and s.grasp_phase == "idle" for s in samples)
    assert all(s.alpha == 0.0 and s.joy_x == 0.0 for s in samples)
    travel = float(np.linalg.norm(samples[-1].p_tcp - samples[0].p_tcp))
    assert travel < 1e-3
    assert loop.refused_ticks == 200


def test_a_refusal_is_reported_once_per_run_of_refused_reads(twin_robot, caplog):
    """Valid, invalid for 50 ticks, valid, invalid again: two reports; motion only when valid."""
    twin_robot.reset("cylinder", "far")

    def make(t: float) -> Any:
        k = round(t / PERIOD)
        if 50 <= k < 100 or 150 <= k < 160:
            return NotAnInputState(math.nan, 1.0, 0.0, False, 0.0, t)
        return _full(t)

    reports: list[tuple[float, str]] = []
    loop = ControlLoop(
        twin_robot,
        _Script(make),
        MemoryRecorder(),
        goal_position("cylinder", "far"),
        config=LoopConfig(alpha_fixed=0.0),
        clock=SimulatedClock(),
        on_input_refused=lambda t, reason: reports.append((t, reason)),
    )
    with caplog.at_level(logging.WARNING, logger="backend.control.loop"):
        loop.run(max_ticks=200)
    samples = loop.recorder.samples  # type: ignore[attr-defined]
    assert [round(t / PERIOD) for t, _ in reports] == [50, 150]
    assert all("InputState" in reason for _, reason in reports)
    refused = [r for r in caplog.records if "input refused" in r.getMessage()]
    assert len(refused) == 2
    assert loop.refused_episodes == 2
    assert loop.refused_ticks == 60
    for k, s in enumerate(samples):
        bad = 50 <= k < 100 or 150 <= k < 160
        assert s.stale_input == bad, k
        assert bool(s.a_out.any()) != bad, k


def test_the_same_valid_input_is_checked_once_not_per_tick(twin_robot, monkeypatch):
    """The check runs on each new object only: a held input costs nothing per tick."""
    import backend.control.loop as loop_module  # noqa: PLC0415

    calls = []
    real = loop_module.input_problem

    def counting(state: object) -> str | None:
        calls.append(state)
        return real(state)

    monkeypatch.setattr(loop_module, "input_problem", counting)
    twin_robot.reset("cylinder", "far")
    held = _full(0.0)
    loop = ControlLoop(
        twin_robot,
        _Script(lambda t: held),
        MemoryRecorder(),
        goal_position("cylinder", "far"),
        clock=SimulatedClock(),
    )
    loop.run(max_ticks=40)
    assert calls == [held]


class _EventLog:
    """A trial store that only keeps its events (the service runs no trial here)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []

    def add_event(self, kind: str, *, trial_id: int | None, t: float | None, detail: dict) -> None:
        self.events.append((kind, detail))


def test_the_service_logs_one_input_rejected_event_per_run_of_refused_reads():
    robot = TwinRobot()
    store = _EventLog()
    service = ControlService(robot, store, clock=SimulatedClock())  # type: ignore[arg-type]
    robot.connect()
    robot.reset("cylinder", "far")
    bad = NotAnInputState(math.nan, 1.0, 0.0, False, 0.0, 0.0)
    # The gate's source is what a trial's input comes through (the hub, or a rehearsal's).
    service._gate.source = _Script(lambda t: bad)
    service._gate.open = True
    for k in range(30):
        service.loop.tick(k * PERIOD)
    rejected = [d for kind, d in store.events if kind == "input_rejected"]
    assert len(rejected) == 1
    assert rejected[0]["client"] == "control loop"
    assert "InputState" in rejected[0]["error"]
    robot.disconnect()
