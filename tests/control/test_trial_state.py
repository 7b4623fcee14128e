"""The trial's state machine: every transition from every state, against a model of it."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from backend.control.errors import ServiceError
from backend.control.sample import Sample
from backend.control.trial_state import (
    ALLOWED_FROM,
    PRE_START_MAX_EVENTS,
    ArmedTrial,
    RunningTrial,
    TrialState,
    TrialStateMachine,
    TrialTransitionError,
    tick_events,
)
from backend.vocabulary import EventKind, GraspPhase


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


def sample(alpha: float, button: bool, stale: bool, phase: str, age: float) -> Sample:
    z = np.zeros(3)
    return Sample(
        0, 1.0, alpha, 0.0, 0.0, 0.0, button, age, z, z, z, z, z, math.nan, z,
        np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(7), np.zeros(7), 0.08, phase,
        stale, False, False, False,
    )  # fmt: skip


ticks = st.tuples(
    st.sampled_from([0.0, 0.25, 1.0]),
    st.booleans(),
    st.booleans(),
    st.sampled_from([str(p) for p in GraspPhase]),
    st.sampled_from([0.004, math.inf]),
)


@given(ticks, ticks)
def test_a_tick_records_exactly_what_changed_since_the_tick_before(a: tuple, b: tuple) -> None:
    prev, s = sample(*a), sample(*b)
    events = dict(tick_events(prev, s))
    assert (EventKind.ALPHA_CHANGE in events) == (s.alpha != prev.alpha)
    assert (EventKind.BUTTON in events) == (s.grasp_button != prev.grasp_button)
    assert (EventKind.STALE_INPUT in events) == (s.stale_input != prev.stale_input)
    phase_kinds = {EventKind.GRASP_PHASE, EventKind.GRASP_RESULT} & events.keys()
    assert bool(phase_kinds) == (s.grasp_phase != prev.grasp_phase)
    if phase_kinds:
        (kind,) = phase_kinds
        assert (kind == EventKind.GRASP_RESULT) == GraspPhase(s.grasp_phase).finished
    if EventKind.STALE_INPUT in events:
        age = events[EventKind.STALE_INPUT]["input_age_s"]
        assert age == (s.input_age if math.isfinite(s.input_age) else None)
    if EventKind.ALPHA_CHANGE in events:
        assert events[EventKind.ALPHA_CHANGE] == {"from": prev.alpha, "to": s.alpha}


def test_the_armed_time_keeps_at_most_its_share_of_dial_changes() -> None:
    trial = armed("cylinder/far")
    for i in range(PRE_START_MAX_EVENTS + 5):
        trial.note_alpha_change(float(i), 0.5, 0.6)
    assert len(trial.alpha_changes) == PRE_START_MAX_EVENTS
    assert trial.alpha_changes[0] == (0.0, {"from": 0.5, "to": 0.6})
