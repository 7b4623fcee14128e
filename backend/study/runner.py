"""The guided runner: an explicit state machine over a participant's plan.

A session is at one step of its plan (``step_index``) and that step is at one
``stage``:

- ``ready``: an instruction waits for *continue*; a trial waits for *start*.
- ``running``: the step's trial runs; it leaves by ``trial_ended``.
- ``review``: the trial ended normally; the experimenter *confirms* its
  success (the robot's proposal, or a logged correction) or *re-runs* it.
- ``confirmed``: a repeatable (teleoperation training) trial was confirmed:
  *continue*, or *repeat* it.
- ``interrupted``: the trial was stopped, e-stopped or cut by a restart: *re-run*
  it (a logged deviation with a reason) or *skip* it.
- ``awaiting_tablet``: a survey step waits for the tablet; it leaves when every
  screen is saved (``survey_completed``), or by *re-run* back to a trial it rates
  whose record is not whole (the service checks it and says which trial:
  ``Action.back_to``).
- ``done``: past the last step (the session is completed).

Everywhere but ``running`` the experimenter may *skip* the step (with a
reason, logged) and *pause*; while paused only *resume* (and the blinding
switch) is accepted. ``apply`` is a pure function: it returns the next state
and what to record, or raises ``TransitionError`` with a message that says
what is possible instead. The study service executes the effects and stores
the state; nothing here touches the robot or the database.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Final

from backend.study.plan import Plan, Step
from backend.vocabulary import EventKind, SessionStage

Stage = SessionStage
STAGES: Final[tuple[str, ...]] = tuple(SessionStage)
#: What the experimenter can ask for (the panel's buttons).
EXPERIMENTER_ACTIONS: Final[tuple[str, ...]] = (
    "continue",
    "start_trial",
    "confirm",
    "repeat",
    "rerun",
    "skip",
    "pause",
    "resume",
    "unblind",
    "blind",
)
#: What a client may ask of a session: the runner's actions, and stopping the running trial
#: (the service's; the runner hears of it as ``trial_ended``).
SESSION_ACTIONS: Final[tuple[str, ...]] = ("stop_trial", *EXPERIMENTER_ACTIONS)
#: What the system reports (never sent by a client).
SYSTEM_ACTIONS: Final[tuple[str, ...]] = ("trial_started", "trial_ended", "survey_completed")
#: Actions that need a reason (they are deviations from the plan, or lift the blinding).
NEEDS_REASON: Final[frozenset[str]] = frozenset({"rerun", "skip", "unblind"})


class TransitionError(ValueError):
    """An action the current state does not allow; the message says what is allowed."""


@dataclass(frozen=True)
class SessionState:
    """Where a session stands; what the database stores in ``sessions``."""

    step_index: int = 0
    stage: Stage = SessionStage.READY
    attempt: int = 1
    trial_id: int | None = None
    proposed_success: bool | None = None
    paused: bool = False
    unblinded: bool = False

    @property
    def completed(self) -> bool:
        """Past the last step."""
        return self.stage == "done"


@dataclass(frozen=True)
class Action:
    """One request: the action's name and what it carries."""

    name: str
    reason: str | None = None
    #: ``confirm``: the success the experimenter accepts.
    success: bool | None = None
    #: ``trial_started`` / ``trial_ended``: which trial.
    trial_id: int | None = None
    #: ``trial_ended``: the trial's status (ok, aborted, interrupted) and the robot's verdict.
    status: str | None = None
    grasp_success: bool | None = None
    #: ``rerun`` from a survey: the index of the trial step to run again, and its attempt.
    back_to: tuple[int, int] | None = None


@dataclass(frozen=True)
class Record:
    """Something the service must store with the transition.

    ``kind`` is ``step_action`` (every transition) or ``deviation`` (re-run,
    skip, repeat, correction); ``confirm_trial`` asks for the trial's
    ``success_confirmed`` to be set.
    """

    kind: str
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Transition:
    """The outcome of ``apply``: the new state and what to record."""

    state: SessionState
    records: tuple[Record, ...]
    #: ``success_confirmed`` to store on ``state``'s previous trial (confirm only).
    confirm_trial: tuple[int, bool] | None = None


def initial_state(plan: Plan) -> SessionState:
    """A new session, at the plan's first step."""
    return _enter(plan, SessionState(), 0)


def current_step(plan: Plan, state: SessionState) -> Step | None:
    """The step the session is at (None once completed)."""
    return None if state.completed else plan.steps[state.step_index]


def _enter(plan: Plan, state: SessionState, index: int) -> SessionState:
    """``state`` moved to step ``index`` (or to done past the end), fresh."""
    base = dataclasses.replace(
        state, step_index=index, attempt=1, trial_id=None, proposed_success=None
    )
    if index >= len(plan.steps):
        return dataclasses.replace(base, step_index=len(plan.steps), stage=SessionStage.DONE)
    kind = plan.steps[index].kind
    return dataclasses.replace(
        base, stage=SessionStage.AWAITING_TABLET if kind == "survey" else SessionStage.READY
    )


def allowed_actions(plan: Plan, state: SessionState) -> list[str]:
    """The experimenter actions ``state`` accepts now, in the panel's order."""
    out = []
    for name in EXPERIMENTER_ACTIONS:
        action = Action(name, reason="x", success=True)
        try:
            apply(plan, state, action)
        except TransitionError:
            continue
        out.append(name)
    return out


def apply(plan: Plan, state: SessionState, action: Action) -> Transition:  # noqa: PLR0911
    """The transition ``action`` makes from ``state``; ``TransitionError`` if it is illegal."""
    name = action.name
    if name not in EXPERIMENTER_ACTIONS and name not in SYSTEM_ACTIONS:
        known = ", ".join(EXPERIMENTER_ACTIONS)
        raise TransitionError(f"unknown action {name!r}; actions: {known}")
    if name in NEEDS_REASON and not (action.reason and action.reason.strip()):
        raise TransitionError(f"{name!r} needs a reason (it is logged as a deviation)")
    step = current_step(plan, state)
    where = _where(step, state)

    # Switches that work in any state.
    if name == "unblind":
        if state.unblinded:
            raise TransitionError("the experimenter's view is unblinded already")
        return _go(state, dataclasses.replace(state, unblinded=True), action, step)
    if name == "blind":
        if not state.unblinded:
            raise TransitionError("the experimenter's view is blinded already")
        return _go(state, dataclasses.replace(state, unblinded=False), action, step)

    # Reports of the world are accepted while paused: the world does not pause. A trial
    # only starts at the experimenter's request, which a pause refuses (a paused session
    # never has a running trial).
    if name == "trial_started":
        if state.stage != "ready" or step is None or step.kind != "trial":
            raise TransitionError(f"no trial can start {where}")
        if state.paused:
            raise TransitionError("the session is paused; resume it before starting a trial")
        if action.trial_id is None:
            raise TransitionError("trial_started needs the trial's id")
        new = dataclasses.replace(state, stage=SessionStage.RUNNING, trial_id=action.trial_id)
        return _go(state, new, action, step)
    if name == "trial_ended":
        if state.stage != "running" or action.trial_id != state.trial_id:
            raise TransitionError(f"trial {action.trial_id} is not the one running {where}")
        if action.status == "ok":
            new = dataclasses.replace(
                state, stage=SessionStage.REVIEW, proposed_success=action.grasp_success
            )
        else:
            new = dataclasses.replace(state, stage=SessionStage.INTERRUPTED, proposed_success=None)
        return _go(state, new, action, step)
    if name == "survey_completed":
        if state.stage != "awaiting_tablet":
            raise TransitionError(f"no survey is open {where}")
        return _go(state, _enter(plan, state, state.step_index + 1), action, step)

    if state.completed:
        raise TransitionError("the session is completed; nothing is left to do")
    assert step is not None
    if name == "resume":
        if not state.paused:
            raise TransitionError("the session is not paused")
        return _go(state, dataclasses.replace(state, paused=False), action, step)
    if state.paused:
        raise TransitionError(f"the session is paused; resume it before {name!r}")
    if name == "pause":
        if state.stage == "running":
            raise TransitionError("a trial is running; stop it or let it finish before pausing")
        return _go(state, dataclasses.replace(state, paused=True), action, step)

    if name == "skip":
        if state.stage == "running":
            raise TransitionError("a trial is running; stop it before skipping the step")
        new = _enter(plan, state, state.step_index + 1)
        return _go(state, new, action, step, deviation="skip")
    if name == "continue":
        if step.kind == "instruction" and state.stage == "ready":
            return _go(state, _enter(plan, state, state.step_index + 1), action, step)
        if state.stage == "confirmed":
            return _go(state, _enter(plan, state, state.step_index + 1), action, step)
        raise TransitionError(f"cannot continue {where}: {_hint(step, state)}")
    if name == "start_trial":
        if step.kind != "trial" or state.stage != "ready":
            raise TransitionError(f"cannot start a trial {where}: {_hint(step, state)}")
        return Transition(state, ())  # the service starts it, then reports trial_started
    if name == "confirm":
        if state.stage != "review":
            raise TransitionError(f"nothing to confirm {where}: {_hint(step, state)}")
        if action.success is None:
            raise TransitionError("confirm needs success: true or false")
        assert state.trial_id is not None
        corrected = state.proposed_success is not None and action.success != state.proposed_success
        if step.repeatable:
            new = dataclasses.replace(state, stage=SessionStage.CONFIRMED)
        else:
            new = _enter(plan, state, state.step_index + 1)
        t = _go(state, new, action, step, deviation="correction" if corrected else None)
        return dataclasses.replace(t, confirm_trial=(state.trial_id, action.success))
    if name == "repeat":
        if state.stage != "confirmed":
            raise TransitionError(
                f"cannot repeat {where}: only a confirmed training trial can be repeated"
            )
        new = dataclasses.replace(
            state,
            stage=SessionStage.READY,
            attempt=state.attempt + 1,
            trial_id=None,
            proposed_success=None,
        )
        return _go(state, new, action, step, deviation="repeat")
    if name == "rerun" and state.stage == "awaiting_tablet" and action.back_to is not None:
        index, attempt = action.back_to
        if not (0 <= index < state.step_index and plan.steps[index].kind == "trial"):
            raise TransitionError(
                f"cannot re-run step {index + 1} from {where}: not a trial before it"
            )
        if attempt < 1:
            raise TransitionError(f"a re-run's attempt counts from 1, got {attempt}")
        new = dataclasses.replace(
            state,
            step_index=index,
            stage=SessionStage.READY,
            attempt=attempt,
            trial_id=None,
            proposed_success=None,
        )
        return _go(state, new, action, step, deviation="rerun")
    if name == "rerun":
        if state.stage not in ("interrupted", "review"):
            raise TransitionError(
                f"cannot re-run {where}: only an interrupted or unconfirmed trial can be re-run"
            )
        new = dataclasses.replace(
            state,
            stage=SessionStage.READY,
            attempt=state.attempt + 1,
            trial_id=None,
            proposed_success=None,
        )
        return _go(state, new, action, step, deviation="rerun")
    raise AssertionError(name)  # pragma: no cover - every action is handled above


def recover(
    plan: Plan,
    state: SessionState,
    trial_status: str | None,
    grasp_success: bool | None = None,
) -> Transition | None:
    """After a restart: a session left ``running`` whose trial is no longer running.

    ``trial_status`` is the stored status of ``state.trial_id`` (None if the
    row is gone), ``grasp_success`` its stored verdict (the robot's proposal
    when the trial ended normally but its report was lost). Returns the
    ``trial_ended`` transition, or None when there is nothing to recover.
    """
    if state.stage != "running" or trial_status == "running":
        return None
    return apply(
        plan,
        state,
        Action(
            "trial_ended",
            trial_id=state.trial_id,
            status=trial_status or "interrupted",
            grasp_success=grasp_success if trial_status == "ok" else None,
            reason="recovered after a restart",
        ),
    )


def _where(step: Step | None, state: SessionState) -> str:
    if step is None:
        return "(the session is completed)"
    return f"at step {step.index + 1} ({step.id}, {state.stage})"


def _hint(step: Step, state: SessionState) -> str:
    """What the experimenter can do instead."""
    if state.paused:
        return "resume the session first"
    hints = {
        "ready": "press Continue" if step.kind == "instruction" else "start the trial",
        "running": "wait for the trial to end, or stop it",
        "review": "confirm the trial's success, or re-run it",
        "confirmed": "continue, or repeat the trial",
        "interrupted": "re-run the trial (with a reason) or skip it",
        "awaiting_tablet": "wait for the participant's answers on the tablet",
        "done": "the session is completed",
    }
    return hints[state.stage]


def _go(
    old: SessionState,
    new: SessionState,
    action: Action,
    step: Step | None,
    *,
    deviation: str | None = None,
) -> Transition:
    detail: dict[str, Any] = {
        "action": action.name,
        "step": step.id if step is not None else None,
        "from_stage": old.stage,
        "to_stage": new.stage,
        "attempt": old.attempt,
    }
    if action.reason:
        detail["reason"] = action.reason
    if action.trial_id is not None:
        detail["trial_id"] = action.trial_id
    if action.name == "trial_ended":
        detail["status"] = action.status
        detail["grasp_success"] = action.grasp_success
    if action.back_to is not None:
        detail["rerun_step_index"], detail["rerun_attempt"] = action.back_to
    if action.name == "confirm":
        detail["success"] = action.success
        detail["proposed_success"] = old.proposed_success
    records = [Record(EventKind.STEP_ACTION, detail)]
    if deviation is not None:
        records.append(Record(EventKind.DEVIATION, {**detail, "deviation": deviation}))
    return Transition(new, tuple(records))
