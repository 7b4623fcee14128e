"""The trial's state machine: every transition from every state, against a model of it."""

from __future__ import annotations

import math
from collections import deque

import pytest
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from backend.control.errors import ServiceError
from backend.control.trial_state import (
    ALLOWED_FROM,
    ArmedTrial,
    RunningTrial,
    TrialState,
    TrialStateMachine,
    TrialTransitionError,
)


def armed(spec: str) -> ArmedTrial[str]:
    return ArmedTrial(spec, None, 0.0, deque(maxlen=4))


class TrialStates(RuleBasedStateMachine):
    """Random transitions; a plain model says what each must do, or that it must be refused."""

    def __init__(self) -> None:
        super().__init__()
        self.machine: TrialStateMachine[str] = TrialStateMachine()
        # The model: where the trial stands, what is armed, what runs.
        self.state = TrialState.IDLE
        self.armed: ArmedTrial[str] | None = None
        self.running: RunningTrial[str] | None = None
        self.next_id = 1

    def refused(self, transition: str, call: object) -> None:
        before = (self.machine.state, self.machine.armed, self.machine.running)
        with pytest.raises(TrialTransitionError) as info:
            call()  # type: ignore[operator]
        err = info.value
        assert isinstance(err, ServiceError)  # the API answers it as a conflict
        assert err.transition == transition and err.state is self.state
        assert err.expected == ALLOWED_FROM[transition]  # type: ignore[index]
        assert str(self.state) in str(err)  # says what came ...
        assert all(str(s) in str(err) for s in err.expected)  # ... and what was expected
        assert (self.machine.state, self.machine.armed, self.machine.running) == before

    @rule(spec=st.sampled_from(["cylinder/far", "cylinder/near", "box/far"]))
    def arm(self, spec: str) -> None:
        new = armed(spec)
        if self.state is TrialState.RUNNING:
            self.refused("arm", lambda: self.machine.arm(new))
            return
        self.machine.arm(new)
        self.armed = new
        if self.state is not TrialState.ESTOP:
            self.state = TrialState.ARMED

    @rule()
    def disarm(self) -> None:
        if self.armed is None or self.state is TrialState.RUNNING:
            self.refused("disarm", self.machine.disarm)
            return
        assert self.machine.disarm() is self.armed
        self.armed = None
        if self.state is TrialState.ARMED:
            self.state = TrialState.IDLE

    @rule()
    def start(self) -> None:
        trial = RunningTrial(self.next_id, "cylinder/far", 0.0)
        if self.state in (TrialState.RUNNING, TrialState.ESTOP):
            self.refused("start", lambda: self.machine.start(trial))
            return
        assert self.machine.start(trial) is self.armed
        self.next_id += 1
        self.state, self.armed, self.running = TrialState.RUNNING, None, trial

    @rule()
    def end(self) -> None:
        if self.state is not TrialState.RUNNING:
            self.refused("end", self.machine.end)
            return
        assert self.machine.end() is self.running
        self.state, self.running = TrialState.IDLE, None

    @rule()
    def engage_estop(self) -> None:
        if self.state is TrialState.RUNNING:
            self.refused("engage_estop", self.machine.engage_estop)
            return
        self.machine.engage_estop()
        self.state = TrialState.ESTOP

    @rule()
    def release_estop(self) -> None:
        if self.state is not TrialState.ESTOP:
            self.refused("release_estop", self.machine.release_estop)
            return
        self.machine.release_estop()
        self.state = TrialState.IDLE if self.armed is None else TrialState.ARMED

    @precondition(lambda self: self.state is TrialState.RUNNING)
    @rule(theta=st.floats(allow_nan=True, allow_infinity=False, width=32))
    def tick(self, theta: float) -> None:
        running = self.machine.running
        assert running is not None
        n = running.theta_n
        running.add_theta_d(theta)
        assert running.theta_n == n + (not math.isnan(theta))

    @invariant()
    def matches_the_model(self) -> None:
        m = self.machine
        assert (m.state, m.armed, m.running) == (self.state, self.armed, self.running)
        for transition, states in ALLOWED_FROM.items():
            allowed = m.state in states and (transition != "disarm" or m.armed is not None)
            assert m.allows(transition) == allowed  # type: ignore[arg-type]

    @invariant()
    def each_state_holds_its_trial(self) -> None:
        m = self.machine
        assert (m.state is TrialState.RUNNING) == (m.running is not None)
        if m.state is TrialState.ARMED:
            assert m.armed is not None
        if m.state is TrialState.IDLE:
            assert m.armed is None


TestTrialStates = TrialStates.TestCase


def test_a_refused_start_says_what_was_expected_and_what_came() -> None:
    machine: TrialStateMachine[str] = TrialStateMachine()
    machine.start(RunningTrial(7, "cylinder/far", 0.0))
    with pytest.raises(TrialTransitionError) as info:
        machine.start(RunningTrial(8, "cylinder/far", 0.0))
    assert str(info.value) == (
        "trial 7 is still running; stop it before starting another "
        "(start expects the trial idle or armed, but it is running)"
    )
    assert machine.running is not None and machine.running.trial_id == 7


def test_the_mean_disagreement_skips_nan_ticks() -> None:
    trial = RunningTrial(1, "cylinder/far", 0.0)
    assert trial.theta_d_mean_rad is None
    for theta in (0.2, float("nan"), 0.4):
        trial.add_theta_d(theta)
    assert trial.theta_d_mean_rad == pytest.approx(0.3)
