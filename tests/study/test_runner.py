"""The guided runner as a pure state machine: every legal path, every refusal, recovery.

The reference below (``ACCEPTS`` and ``expected``) is written from the
runner's documented rules, not from its code: which action each stage of each
kind of step accepts, what a pause, the blinding switch and a completed
session allow, and what each accepted action leads to. Every state a plan can
reach is checked against it with every action and a spread of payloads, and
random walks check that no sequence of actions leaves the state inconsistent.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from functools import cache

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from backend.study.plan import MAX_SEED, Plan, Step, draw_plan
from backend.study.runner import (
    EXPERIMENTER_ACTIONS,
    STAGES,
    SYSTEM_ACTIONS,
    Action,
    SessionState,
    Transition,
    TransitionError,
    allowed_actions,
    apply,
    current_step,
    initial_state,
    recover,
)

SEEDS = (0, 1, 7, 2024, MAX_SEED)
ALL_ACTIONS = (*EXPERIMENTER_ACTIONS, *SYSTEM_ACTIONS)
REASON = "the participant asked for a break"
BLANK_REASONS = (None, "", "   ", "\t\n")
NEEDS_REASON = {"rerun", "skip", "unblind"}

#: The experimenter actions each (step kind, stage) accepts when the session is neither
#: paused nor completed (the blinding switch aside): from the runner's documented rules.
ACCEPTS: dict[tuple[str, str], frozenset[str]] = {
    ("instruction", "ready"): frozenset({"continue", "skip", "pause"}),
    ("survey", "awaiting_tablet"): frozenset({"skip", "pause"}),
    ("trial", "ready"): frozenset({"start_trial", "skip", "pause"}),
    ("trial", "running"): frozenset(),
    ("trial", "review"): frozenset({"confirm", "rerun", "skip", "pause"}),
    ("trial", "confirmed"): frozenset({"continue", "repeat", "skip", "pause"}),
    ("trial", "interrupted"): frozenset({"rerun", "skip", "pause"}),
}
#: The system report each (step kind, stage) accepts.
REPORTS: dict[tuple[str, str], str] = {
    ("trial", "ready"): "trial_started",
    ("trial", "running"): "trial_ended",
    ("survey", "awaiting_tablet"): "survey_completed",
}
#: Stages a trial step is in while one of its trials is the step's current trial.
WITH_TRIAL = frozenset({"running", "review", "confirmed", "interrupted"})


@cache
def plan_of(seed: int) -> Plan:
    return draw_plan(seed)


# --- the reference ----------------------------------------------------------------------


def step_of(plan: Plan, state: SessionState) -> Step | None:
    return None if state.stage == "done" else plan.steps[state.step_index]


def accepts(plan: Plan, state: SessionState, action: Action) -> bool:  # noqa: PLR0911
    """Does the protocol allow ``action`` in ``state``?"""
    name = action.name
    if name not in ALL_ACTIONS:
        return False
    if name in NEEDS_REASON and not (action.reason or "").strip():
        return False
    # The blinding switch works in every state, also paused and completed.
    if name == "unblind":
        return not state.unblinded
    if name == "blind":
        return state.unblinded
    step = step_of(plan, state)
    if step is None:  # completed: nothing else
        return False
    key = (step.kind, state.stage)
    if name in SYSTEM_ACTIONS:
        if REPORTS.get(key) != name:
            return False
        if name == "trial_started":  # a trial is started by the experimenter: not while paused
            return action.trial_id is not None and not state.paused
        if name == "trial_ended":  # the world does not pause: accepted while paused
            return action.trial_id == state.trial_id
        return True
    if state.paused:
        return name == "resume"
    if name == "confirm" and action.success is None:
        return False
    return name in ACCEPTS[key]


def enter(plan: Plan, state: SessionState, index: int) -> SessionState:
    """``state`` at the start of step ``index`` (done past the last one)."""
    fresh = dataclasses.replace(
        state, step_index=index, attempt=1, trial_id=None, proposed_success=None
    )
    if index >= len(plan.steps):
        return dataclasses.replace(fresh, step_index=len(plan.steps), stage="done")
    stage = "awaiting_tablet" if plan.steps[index].kind == "survey" else "ready"
    return dataclasses.replace(fresh, stage=stage)


def expected(plan: Plan, state: SessionState, action: Action) -> SessionState:  # noqa: PLR0911
    """The state an accepted ``action`` leads to."""
    r = dataclasses.replace
    step = step_of(plan, state)
    name = action.name
    if name == "unblind":
        return r(state, unblinded=True)
    if name == "blind":
        return r(state, unblinded=False)
    if name == "pause":
        return r(state, paused=True)
    if name == "resume":
        return r(state, paused=False)
    if name == "start_trial":
        return state
    if name == "trial_started":
        return r(state, stage="running", trial_id=action.trial_id)
    if name == "trial_ended":
        if action.status == "ok":
            return r(state, stage="review", proposed_success=action.grasp_success)
        return r(state, stage="interrupted", proposed_success=None)
    if name in ("repeat", "rerun"):
        return r(
            state, stage="ready", attempt=state.attempt + 1, trial_id=None, proposed_success=None
        )
    if name == "confirm" and step is not None and step.repeatable:
        return r(state, stage="confirmed")
    # continue, skip, survey_completed, confirm of a step that is not repeatable
    return enter(plan, state, state.step_index + 1)


def check_invariants(plan: Plan, state: SessionState) -> None:
    """What every state the runner produces satisfies."""
    n = len(plan.steps)
    assert state.stage in STAGES
    assert 0 <= state.step_index <= n
    assert (state.stage == "done") == (state.step_index == n) == state.completed
    assert state.attempt >= 1
    assert (state.trial_id is not None) == (state.stage in WITH_TRIAL), state
    if state.stage not in ("review", "confirmed"):
        assert state.proposed_success is None, state
    assert not (state.paused and state.stage == "running"), state
    step = current_step(plan, state)
    if step is None:
        assert state.attempt == 1 and not state.paused
        return
    assert step.index == state.step_index
    if step.kind == "survey":
        assert state.stage == "awaiting_tablet" and state.attempt == 1
    elif step.kind == "instruction":
        assert state.stage == "ready" and state.attempt == 1
    else:
        assert state.stage in ("ready", *WITH_TRIAL)
        if state.stage == "confirmed":
            assert step.repeatable


# --- helpers ----------------------------------------------------------------------------


def do(plan: Plan, state: SessionState, name: str, **kw: object) -> Transition:
    """Apply an action that must be accepted, and check it against the reference."""
    action = Action(name, **kw)  # type: ignore[arg-type]
    assert accepts(plan, state, action), f"the reference refuses {action} in {state}"
    t = apply(plan, state, action)
    assert t.state == expected(plan, state, action)
    check_invariants(plan, t.state)
    return t


def refused(plan: Plan, state: SessionState, name: str, **kw: object) -> str:
    """Apply an action that must be refused; its message."""
    action = Action(name, **kw)  # type: ignore[arg-type]
    assert not accepts(plan, state, action)
    with pytest.raises(TransitionError) as info:
        apply(plan, state, action)
    message = str(info.value)
    assert message.strip()
    return message


def at_step(plan: Plan, step_id: str) -> SessionState:
    """The state at the start of a step, reached by skipping every step before it."""
    state = initial_state(plan)
    while plan.steps[state.step_index].id != step_id:
        state = do(plan, state, "skip", reason="reaching the step under test").state
    return state


def run_trial(
    plan: Plan,
    state: SessionState,
    trial_id: int,
    status: str = "ok",
    grasp: bool | None = True,
) -> SessionState:
    """start_trial, trial_started, trial_ended: the state after the trial."""
    t = do(plan, state, "start_trial")
    assert t.state == state and t.records == ()
    state = do(plan, state, "trial_started", trial_id=trial_id).state
    assert state.stage == "running"
    return do(
        plan, state, "trial_ended", trial_id=trial_id, status=status, grasp_success=grasp
    ).state


def first_step(plan: Plan, pred: Callable[[Step], bool]) -> Step:
    return next(s for s in plan.steps if pred(s))


def stage_samples(plan: Plan, step: Step) -> Iterator[SessionState]:
    """Every stage ``step`` can be in, each reached by legal actions, plain and paused."""
    entry = at_step(plan, step.id)
    states = [entry]
    if step.kind == "trial":
        running = do(plan, do(plan, entry, "start_trial").state, "trial_started", trial_id=41)
        states.append(running.state)
        for grasp in (True, False, None):
            review = run_trial(plan, entry, 41, "ok", grasp)
            states.append(review)
            if step.repeatable:
                states.append(do(plan, review, "confirm", success=bool(grasp)).state)
        for status in ("aborted", "interrupted"):
            states.append(run_trial(plan, entry, 41, status, None))
        states.append(do(plan, states[-1], "rerun", reason=REASON).state)  # attempt 2, ready
    for s in states:
        yield s
        if s.stage != "running":
            yield do(plan, s, "pause").state
    for s in list(states):
        yield do(plan, s, "unblind", reason=REASON).state


def payloads(state: SessionState, name: str) -> Iterator[Action]:
    """``name`` with every kind of payload: reasons, successes, trial ids, statuses."""
    other = (state.trial_id or 0) + 1000
    for reason in (None, "   ", REASON):
        for success in (None, True, False):
            for trial_id in {None, state.trial_id, other}:
                yield Action(
                    name,
                    reason=reason,
                    success=success,
                    trial_id=trial_id,
                    status="ok",
                    grasp_success=True,
                )
    if name == "trial_ended":
        for status in ("aborted", "interrupted", "ok"):
            for grasp in (True, False, None):
                yield Action(name, trial_id=state.trial_id, status=status, grasp_success=grasp)


# --- the whole plan, walked -------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_walking_the_plan_with_its_legal_actions_reaches_done_at_the_end(seed: int):
    plan = plan_of(seed)
    state = initial_state(plan)
    assert state == SessionState(step_index=0, stage="ready")
    trial_id = 0
    visited = []
    for step in plan.steps:
        assert state.step_index == step.index and current_step(plan, state) == step
        visited.append(step.id)
        records = []
        if step.kind == "instruction":
            assert allowed_actions(plan, state) == ["continue", "skip", "pause", "unblind"]
            t = do(plan, state, "continue")
            records += t.records
        elif step.kind == "survey":
            assert state.stage == "awaiting_tablet"
            assert allowed_actions(plan, state) == ["skip", "pause", "unblind"]
            t = do(plan, state, "survey_completed")
            records += t.records
        else:
            trial_id += 1
            assert allowed_actions(plan, state) == ["start_trial", "skip", "pause", "unblind"]
            t = do(plan, state, "start_trial")
            t = do(plan, t.state, "trial_started", trial_id=trial_id)
            records += t.records
            assert allowed_actions(plan, t.state) == ["unblind"]
            t = do(plan, t.state, "trial_ended", trial_id=trial_id, status="ok", grasp_success=True)
            records += t.records
            assert t.state.stage == "review" and t.state.proposed_success is True
            assert allowed_actions(plan, t.state) == [
                "confirm",
                "rerun",
                "skip",
                "pause",
                "unblind",
            ]
            t = do(plan, t.state, "confirm", success=True)
            assert t.confirm_trial == (trial_id, True)
            records += t.records
            if step.repeatable:
                assert t.state.stage == "confirmed"
                assert allowed_actions(plan, t.state) == [
                    "continue",
                    "repeat",
                    "skip",
                    "pause",
                    "unblind",
                ]
                t = do(plan, t.state, "continue")
                records += t.records
        assert records
        for record in records:
            assert record.kind == "step_action"  # no deviation on the plain path
            assert record.detail["step"] == step.id
        state = t.state
    assert visited == [s.id for s in plan.steps]
    assert state.completed and state.stage == "done"
    assert state.step_index == len(plan.steps)
    assert current_step(plan, state) is None
    assert trial_id == sum(s.kind == "trial" for s in plan.steps)
    assert allowed_actions(plan, state) == ["unblind"]


# --- the legal detours ------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_repeat_is_for_confirmed_repeatable_training_trials_and_counts_attempts(seed: int):
    plan = plan_of(seed)
    repeatable = [s for s in plan.steps if s.repeatable]
    assert [s.id for s in repeatable] == [
        "teleop_training/pringles",
        "teleop_training/holder",
        "teleop_training/tomato_paste",
    ]
    for step in repeatable:
        state = at_step(plan, step.id)
        refused(plan, state, "repeat")
        for attempt in (1, 2, 3):
            assert state.attempt == attempt
            review = run_trial(plan, state, 100 + attempt)
            assert "only a confirmed training trial" in refused(plan, review, "repeat")
            confirmed = do(plan, review, "confirm", success=True).state
            assert confirmed.stage == "confirmed" and confirmed.trial_id == 100 + attempt
            t = do(plan, confirmed, "repeat")
            assert [r.kind for r in t.records] == ["step_action", "deviation"]
            assert t.records[1].detail["deviation"] == "repeat"
            assert t.records[1].detail["step"] == step.id
            assert t.records[1].detail["attempt"] == attempt
            state = t.state
            assert (state.stage, state.attempt, state.trial_id) == ("ready", attempt + 1, None)
        # Continue from confirmed moves on, with the attempt counter reset.
        confirmed = do(plan, run_trial(plan, state, 200), "confirm", success=False).state
        nxt = do(plan, confirmed, "continue").state
        assert (nxt.step_index, nxt.attempt) == (step.index + 1, 1)
    # A trial that is not repeatable never reaches confirmed: confirm moves on.
    for step in (s for s in plan.steps if s.kind == "trial" and not s.repeatable):
        review = run_trial(plan, at_step(plan, step.id), 7)
        refused(plan, review, "repeat")
        after = do(plan, review, "confirm", success=True).state
        assert after.step_index == step.index + 1
        if after.stage != "done":
            refused(plan, after, "repeat")
        break


@pytest.mark.parametrize("status", ["aborted", "interrupted"])
def test_rerun_after_an_interruption_needs_a_reason_and_counts_the_attempt(status: str):
    plan = plan_of(1)
    for step in [s for s in plan.steps if s.kind == "trial"][::4]:
        state = at_step(plan, step.id)
        cut = run_trial(plan, state, 5, status, None)
        assert (cut.stage, cut.trial_id, cut.proposed_success) == ("interrupted", 5, None)
        assert allowed_actions(plan, cut) == ["rerun", "skip", "pause", "unblind"]
        refused(plan, cut, "confirm", success=True)
        refused(plan, cut, "continue")
        for blank in BLANK_REASONS:
            assert "needs a reason" in refused(plan, cut, "rerun", reason=blank)
        t = do(plan, cut, "rerun", reason=REASON)
        assert (t.state.stage, t.state.attempt, t.state.trial_id) == ("ready", 2, None)
        deviation = t.records[1]
        assert deviation.kind == "deviation"
        assert deviation.detail == {
            "action": "rerun",
            "step": step.id,
            "from_stage": "interrupted",
            "to_stage": "ready",
            "attempt": 1,
            "reason": REASON,
            "deviation": "rerun",
        }
        again = run_trial(plan, t.state, 6)
        assert (again.stage, again.attempt, again.trial_id) == ("review", 2, 6)


def test_rerun_of_an_unconfirmed_trial_from_review():
    plan = plan_of(0)
    step = first_step(plan, lambda s: s.phase == "perception" and s.kind == "trial")
    review = run_trial(plan, at_step(plan, step.id), 9, "ok", False)
    t = do(plan, review, "rerun", reason="the can slipped before the grasp")
    assert t.state.attempt == 2 and t.state.stage == "ready"
    assert t.confirm_trial is None  # a re-run trial is never confirmed
    assert t.records[1].detail["deviation"] == "rerun"
    assert t.records[1].detail["from_stage"] == "review"


def test_skip_works_with_a_reason_from_every_stage_but_running():
    plan = plan_of(7)
    seen: set[tuple[str, str]] = set()
    for step in plan.steps:
        for state in stage_samples(plan, step):
            if state.paused or state.unblinded:
                continue
            if state.stage == "running":
                assert "stop it" in refused(plan, state, "skip", reason=REASON)
                continue
            for blank in BLANK_REASONS:
                refused(plan, state, "skip", reason=blank)
            t = do(plan, state, "skip", reason=REASON)
            assert t.state.step_index == step.index + 1
            assert [r.kind for r in t.records] == ["step_action", "deviation"]
            assert t.records[1].detail["deviation"] == "skip"
            assert t.records[1].detail["reason"] == REASON
            assert t.records[1].detail["step"] == step.id
            assert t.confirm_trial is None
            seen.add((step.kind, state.stage))
    assert seen == {k for k in ACCEPTS if k[1] != "running"}


def test_pause_and_resume_from_every_stage_but_running_return_to_the_same_place():
    plan = plan_of(7)
    seen = set()
    for step in plan.steps:
        for state in stage_samples(plan, step):
            if state.paused:
                continue
            if state.stage == "running":
                assert "running" in refused(plan, state, "pause")
                refused(plan, state, "resume")
                continue
            refused(plan, state, "resume")
            paused = do(plan, state, "pause").state
            refused(plan, paused, "pause")
            assert "resume" in refused(plan, paused, "continue")
            assert do(plan, paused, "resume").state == state
            seen.add(state.stage)
    assert seen == set(STAGES) - {"running", "done"}
    done = enter(plan, SessionState(), len(plan.steps))
    refused(plan, done, "pause")
    refused(plan, done, "resume")


def test_the_blinding_switch_needs_a_reason_to_unblind_and_works_anywhere():
    plan = plan_of(2024)
    step = first_step(plan, lambda s: s.phase == "perception" and s.kind == "trial")
    states = [
        *stage_samples(plan, step),
        enter(plan, SessionState(), len(plan.steps)),
    ]
    for state in states:
        if state.unblinded:
            refused(plan, state, "unblind", reason=REASON)
            t = do(plan, state, "blind")
            assert t.state == dataclasses.replace(state, unblinded=False)
            continue
        refused(plan, state, "blind")
        for blank in BLANK_REASONS:
            assert "needs a reason" in refused(plan, state, "unblind", reason=blank)
        t = do(plan, state, "unblind", reason="a safety check needs the alpha")
        assert t.state == dataclasses.replace(state, unblinded=True)
        assert [r.kind for r in t.records] == ["step_action"]
        assert t.records[0].detail["reason"] == "a safety check needs the alpha"


@pytest.mark.parametrize(
    ("proposed", "success", "correction"),
    [
        (True, True, False),
        (False, False, False),
        (True, False, True),
        (False, True, True),
        (None, True, False),  # the robot could not tell: nothing to correct
        (None, False, False),
    ],
)
def test_confirm_logs_a_correction_only_against_the_robots_proposal(
    proposed: bool | None, success: bool, correction: bool
):
    plan = plan_of(0)
    for step_id in ("teleop_training/holder", "preference/3"):
        review = run_trial(plan, at_step(plan, step_id), 77, "ok", proposed)
        assert review.proposed_success is proposed
        assert "needs success" in refused(plan, review, "confirm")
        t = do(plan, review, "confirm", success=success)
        assert t.confirm_trial == (77, success)
        assert t.records[0].detail["success"] is success
        assert t.records[0].detail["proposed_success"] is proposed
        deviations = [r for r in t.records if r.kind == "deviation"]
        if correction:
            assert len(deviations) == 1
            assert deviations[0].detail["deviation"] == "correction"
            assert deviations[0].detail["step"] == step_id
        else:
            assert deviations == []


def test_trial_reports_must_name_the_running_trial():
    plan = plan_of(0)
    step = first_step(plan, lambda s: s.kind == "trial")
    ready = at_step(plan, step.id)
    assert "needs the trial's id" in refused(plan, ready, "trial_started")
    running = do(plan, ready, "trial_started", trial_id=3).state
    refused(plan, running, "trial_started", trial_id=4)
    for wrong in (None, 2, 4):
        msg = refused(plan, running, "trial_ended", trial_id=wrong, status="ok")
        assert "not the one running" in msg
    refused(plan, ready, "trial_ended", trial_id=None, status="ok")
    refused(plan, ready, "survey_completed")


def test_a_completed_session_accepts_nothing_but_the_blinding_switch():
    plan = plan_of(1)
    last = plan.steps[-1]
    done = do(plan, run_trial(plan, at_step(plan, last.id), 1), "confirm", success=True).state
    assert done.completed and done.step_index == len(plan.steps)
    for name in ALL_ACTIONS:
        if name == "unblind":
            continue
        for action in payloads(done, name):
            assert not accepts(plan, done, action)
            with pytest.raises(TransitionError, match=r"\S"):
                apply(plan, done, action)
    assert "completed" in refused(plan, done, "continue")
    assert allowed_actions(plan, done) == ["unblind"]


@pytest.mark.parametrize("name", ["", "stop", "Continue", "stop_trial", "delete", "skip "])
def test_unknown_actions_are_refused_with_the_list_of_actions(name: str):
    plan = plan_of(0)
    msg = refused(plan, initial_state(plan), name, reason=REASON)
    assert "unknown action" in msg and "continue" in msg


# --- every state x every action against the reference -----------------------------------


@pytest.mark.parametrize("seed", [0, 7])
def test_every_reachable_state_accepts_exactly_what_the_protocol_allows(seed: int):
    plan = plan_of(seed)
    checked = accepted = 0
    kinds_stages = set()
    for step in plan.steps:
        for state in stage_samples(plan, step):
            kinds_stages.add((step.kind, state.stage, state.paused))
            for name in (*ALL_ACTIONS, "bogus"):
                for action in payloads(state, name):
                    checked += 1
                    ok = accepts(plan, state, action)
                    try:
                        t = apply(plan, state, action)
                    except TransitionError as exc:
                        assert not ok, f"{action} refused in {state}: {exc}"
                        assert str(exc).strip()
                        continue
                    assert ok, f"{action} accepted in {state}"
                    accepted += 1
                    assert t.state == expected(plan, state, action), (action, state)
                    check_invariants(plan, t.state)
                    if action.name != "start_trial":
                        assert t.records[0].kind == "step_action"
                        assert t.records[0].detail["step"] == step.id
                        assert t.records[0].detail["action"] == action.name
                        assert t.records[0].detail["from_stage"] == state.stage
                        assert t.records[0].detail["to_stage"] == t.state.stage
            assert set(allowed_actions(plan, state)) == {
                n
                for n in EXPERIMENTER_ACTIONS
                if accepts(plan, state, Action(n, reason=REASON, success=True))
            }
    assert 0 < accepted < checked
    # Every kind of step in each of its stages, plain and paused, was reached.
    for kind, stage in ACCEPTS:
        assert (kind, stage, False) in kinds_stages
        if stage != "running":
            assert (kind, stage, True) in kinds_stages


def test_while_paused_only_resume_the_blinding_switch_and_trial_ends_are_accepted():
    plan = plan_of(0)
    for step in plan.steps[:12]:
        for state in stage_samples(plan, step):
            if not state.paused:
                continue
            ok = {
                n for n in ALL_ACTIONS if any(accepts(plan, state, a) for a in payloads(state, n))
            }
            assert ok <= {"resume", "unblind", "blind", "trial_ended", "survey_completed"}
            assert "resume" in ok
            for name in EXPERIMENTER_ACTIONS:
                if name in ("resume", "unblind", "blind"):
                    continue
                msg = refused(plan, state, name, reason=REASON, success=True)
                assert "paused" in msg
            # A trial cannot start while paused (the service starts none either).
            refused(plan, state, "trial_started", trial_id=5)


# --- recovery after a restart -----------------------------------------------------------


@pytest.mark.parametrize(
    ("status", "grasp", "stage"),
    [
        (None, None, "interrupted"),  # the trial row is gone
        ("interrupted", None, "interrupted"),  # a crash: marked interrupted at start-up
        ("aborted", None, "interrupted"),  # stopped; the report was lost
        ("ok", True, "review"),  # it ended normally; the report was lost
        ("ok", False, "review"),
    ],
)
def test_recover_ends_a_trial_a_restart_cut(status: str | None, grasp: bool | None, stage: str):
    plan = plan_of(0)
    step = first_step(plan, lambda s: s.phase == "assist_training" and s.kind == "trial")
    running = do(
        plan, do(plan, at_step(plan, step.id), "start_trial").state, "trial_started", trial_id=12
    ).state
    t = recover(plan, running, status, grasp)
    assert t is not None
    assert t.state.stage == stage and t.state.step_index == step.index
    assert t.state.trial_id == 12 and t.state.attempt == 1
    assert t.state.proposed_success is grasp
    check_invariants(plan, t.state)
    detail = t.records[0].detail
    assert detail["action"] == "trial_ended" and detail["step"] == step.id
    assert detail["reason"] == "recovered after a restart"
    assert recover(plan, t.state, status, grasp) is None  # nothing left to recover


def test_recover_leaves_alone_what_is_not_cut():
    plan = plan_of(0)
    step = first_step(plan, lambda s: s.kind == "trial")
    for state in stage_samples(plan, step):
        if state.stage == "running":
            assert recover(plan, state, "running") is None  # still running on the arm
        else:
            for status in (None, "ok", "aborted", "interrupted"):
                assert recover(plan, state, status) is None


# --- random walks -----------------------------------------------------------------------

names = st.sampled_from((*ALL_ACTIONS, "bogus"))
reasons = st.sampled_from((*BLANK_REASONS, REASON))
statuses = st.sampled_from(("ok", "aborted", "interrupted"))
maybe_bool = st.sampled_from((None, True, False))


class RunnerWalk(RuleBasedStateMachine):
    """Random actions from a random place in a random plan: never an inconsistent state."""

    def __init__(self) -> None:
        super().__init__()
        self.plan = plan_of(0)
        self.state = initial_state(self.plan)
        self.next_trial = 1

    @initialize(seed=st.sampled_from(SEEDS), start=st.integers(0, 60))
    def place(self, seed: int, start: int) -> None:
        self.plan = plan_of(seed)
        self.state = initial_state(self.plan)
        for _ in range(min(start, len(self.plan.steps))):
            self.state = apply(self.plan, self.state, Action("skip", reason=REASON)).state

    def _try(self, action: Action) -> None:
        ok = accepts(self.plan, self.state, action)
        try:
            t = apply(self.plan, self.state, action)
        except TransitionError as exc:
            assert not ok, f"{action} refused in {self.state}: {exc}"
            assert str(exc).strip()
            return
        assert ok, f"{action} accepted in {self.state}"
        assert t.state == expected(self.plan, self.state, action)
        self.state = t.state

    @rule(
        name=names,
        reason=reasons,
        success=maybe_bool,
        status=statuses,
        grasp=maybe_bool,
        right_trial=st.booleans(),
    )
    def any_action(
        self,
        name: str,
        reason: str | None,
        success: bool | None,
        status: str,
        grasp: bool | None,
        right_trial: bool,
    ) -> None:
        if name == "trial_started":
            trial_id: int | None = self.next_trial if right_trial else None
            self.next_trial += 1
        else:
            trial_id = self.state.trial_id if right_trial else (self.state.trial_id or 0) + 99
        self._try(
            Action(
                name,
                reason=reason,
                success=success,
                trial_id=trial_id,
                status=status,
                grasp_success=grasp,
            )
        )

    @rule(pick=st.integers(0, 100), success=st.booleans(), status=statuses, grasp=maybe_bool)
    def a_legal_action(self, pick: int, success: bool, status: str, grasp: bool | None) -> None:
        """One of the actions allowed now (the panel's buttons or the system's reports)."""
        options = [
            Action(n, reason=REASON, success=success)
            for n in allowed_actions(self.plan, self.state)
        ]
        if self.state.stage == "running":
            options.append(
                Action(
                    "trial_ended", trial_id=self.state.trial_id, status=status, grasp_success=grasp
                )
            )
        if self.state.stage == "awaiting_tablet":
            options.append(Action("survey_completed"))
        step = current_step(self.plan, self.state)
        if self.state.stage == "ready" and step is not None and step.kind == "trial":
            options.append(Action("trial_started", trial_id=self.next_trial))
            self.next_trial += 1
        if options:
            self._try(options[pick % len(options)])

    @invariant()
    def consistent(self) -> None:
        check_invariants(self.plan, self.state)

    @invariant()
    def allowed_actions_are_exactly_the_accepted_ones(self) -> None:
        listed = allowed_actions(self.plan, self.state)
        assert listed == [n for n in EXPERIMENTER_ACTIONS if n in listed]  # the panel's order
        for name in EXPERIMENTER_ACTIONS:
            # The most complete request the panel can send: a reason and a success.
            action = Action(name, reason=REASON, success=True)
            assert (name in listed) == accepts(self.plan, self.state, action), name
            try:
                apply(self.plan, self.state, action)
            except TransitionError:
                assert name not in listed, name
            else:
                assert name in listed, name


RunnerWalk.TestCase.settings = settings(max_examples=80, stateful_step_count=50, deadline=None)
TestRandomWalksNeverLeaveAConsistentState = RunnerWalk.TestCase


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, MAX_SEED),
    walk=st.lists(st.tuples(st.integers(0, 100), st.booleans(), maybe_bool), max_size=300),
)
def test_a_long_legal_walk_of_any_seed_stays_consistent(
    seed: int, walk: list[tuple[int, bool, bool | None]]
) -> None:
    plan = draw_plan(seed)
    state = initial_state(plan)
    next_trial = 1
    for pick, success, grasp in walk:
        options = [Action(n, reason=REASON, success=success) for n in allowed_actions(plan, state)]
        if state.stage == "running":
            options += [
                Action("trial_ended", trial_id=state.trial_id, status=s, grasp_success=grasp)
                for s in ("ok", "ok", "aborted")
            ]
        elif state.stage == "awaiting_tablet":
            options.append(Action("survey_completed"))
        elif (
            state.stage == "ready"
            and not state.paused
            and plan.steps[state.step_index].kind == "trial"
        ):
            options.append(Action("trial_started", trial_id=next_trial))
            next_trial += 1
        if not options:
            break
        action = options[pick % len(options)]
        t = apply(plan, state, action)
        assert t.state == expected(plan, state, action)
        check_invariants(plan, t.state)
        state = t.state
