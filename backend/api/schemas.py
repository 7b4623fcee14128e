"""Request and response bodies of the HTTP API (kept apart from the storage models).

Every request body refuses unknown fields, so a typo is an error rather than a
silently ignored setting.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import Path
from pydantic import BaseModel, ConfigDict, Field, field_validator

from backend.study.runner import SESSION_ACTIONS

#: The largest row id the databases hold (SQLite's and PostgreSQL's 64-bit integers): a
#: larger id cannot be looked up at all (the driver overflows), so it is refused (422).
MAX_ROW_ID = 2**63 - 1
#: A row id in a route's path (``/api/trials/{trial_id}``): 1 ... ``MAX_ROW_ID``.
RowId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="a row id: 1 to 2^63 - 1")]


class Strict(BaseModel):
    """Base of request bodies: unknown fields are refused."""

    model_config = ConfigDict(extra="forbid")


class TrialCreate(Strict):
    """Start a trial: the object (task), its goal pose, and how alpha is set."""

    task: str = Field(description="cylinder, golf_ball, pringles, holder or tomato_paste")
    goal: str = Field(description="near or far (experimental tasks), default (training)")
    alpha_mode: Literal["fixed", "dial"] = Field(
        "dial", description="fixed: alpha stays at `alpha`; dial: the participant sets it"
    )
    alpha: float = Field(0.5, ge=0.0, le=1.0, description="fixed alpha, or the dial's start")
    show_alpha: bool = Field(True, description="show alpha on the participant's display")
    override_dial: bool = Field(
        False,
        description="start although the absolute dial is not at its start (recorded in the "
        "trial_start event)",
    )


class TrialStop(Strict):
    """Stop the running trial."""

    status: Literal["ok", "aborted"] = Field(
        "aborted", description="ok: ended normally; aborted: the trial does not count"
    )


class SceneReset(Strict):
    """Put an object at a goal pose and the arm at the start pose (between trials)."""

    task: str
    goal: str


class Health(BaseModel):
    """What `GET /api/health` answers."""

    status: Literal["ok", "degraded"]
    robot: str
    viser_port: int | None
    viser_experimenter_port: int | None
    loop_hz: float | None
    loop_running: bool
    database: str


class TrialStarted(BaseModel):
    """The id of the trial just started."""

    id: int


class GamepadMapping(Strict):
    """Which gamepad axis or button serves each control, for one `gamepad.id` on one OS."""

    gamepad_id: str = Field(min_length=1, max_length=200)
    os: str = Field(min_length=1, max_length=40)
    x_axis: int = Field(0, ge=0, le=15)
    y_axis: int = Field(1, ge=0, le=15)
    twist_axis: int = Field(2, ge=0, le=15)
    dial_axis: int | None = Field(3, ge=0, le=15)
    grasp_button: int = Field(0, ge=0, le=31)
    invert_x: bool = False
    invert_y: bool = True
    invert_twist: bool = False
    invert_dial: bool = True
    #: A throttle's position is alpha (absolute); an encoder's movement steps it (relative).
    dial_kind: Literal["absolute", "relative"] = "absolute"


class InputChoice(Strict):
    """Where the participant's stick and dial are read: a page, or the service's computer."""

    input: Literal["page", "server"]


class Login(Strict):
    """The experimenter's secret."""

    secret: str = Field(min_length=1, max_length=200)


class ParticipantCreate(Strict):
    """Enrol a participant: a pseudonymous code only, never a name or contact detail."""

    code: str = Field(min_length=1, max_length=32, description="e.g. P07")
    seed: int | None = Field(
        None, ge=0, le=2**53 - 1, description="the plan's seed (default: drawn at random)"
    )
    notes: str = Field("", max_length=2000, description="the experimenter's notes")
    agency_cap_theta_max_deg: float | None = Field(
        None,
        gt=0.0,
        le=180.0,
        description=(
            "run the final training and the preference study under the agency cap with "
            "this theta_max (degrees); default: the paper's protocol, no cap"
        ),
    )
    goal_inference: bool = Field(
        False,
        description=(
            "run the final training and the preference study with the goal inferred: both "
            "experimental objects on the table, the robot not told which; default: the "
            "paper's protocol, the goal known"
        ),
    )


class ReplayOpen(Strict):
    """Replay recorded trials in the panel: one, or two side by side (a perception pair)."""

    trials: list[int] = Field(
        min_length=1, max_length=2, description="trial ids: one, or two side by side"
    )

    @field_validator("trials")
    @classmethod
    def _distinct_positive(cls, trials: list[int]) -> list[int]:
        if any(not 1 <= n <= MAX_ROW_ID for n in trials):
            raise ValueError(f"trial ids are positive, at most 2^63 - 1, got {trials}")
        if len(set(trials)) != len(trials):
            raise ValueError(f"two different trials side by side, got {trials}")
        return trials


class SessionCreate(Strict):
    """Open a session for an enrolled participant."""

    participant_id: int = Field(ge=1, le=MAX_ROW_ID)


class SessionAction(Strict):
    """One of the runner's actions (see ``backend.study.runner``)."""

    action: str = Field(description=f"one of: {', '.join(SESSION_ACTIONS)}")

    @field_validator("action")
    @classmethod
    def _known_action(cls, action: str) -> str:
        if action not in SESSION_ACTIONS:
            raise ValueError(f"unknown action {action!r}; actions: {', '.join(SESSION_ACTIONS)}")
        return action

    reason: str | None = Field(None, max_length=500, description="why (re-run, skip, unblind)")
    success: bool | None = Field(None, description="confirm: did the grasp succeed")
    override_dial: bool = Field(
        False,
        description="start_trial: start although the absolute dial is not at its start "
        "(needs a reason; a logged deviation)",
    )
    revision: int | None = Field(
        None, ge=0, description="the session revision the request saw (refused if stale)"
    )


class TabletAnswers(Strict):
    """One screen's answers from the tablet."""

    screen_key: str = Field(min_length=1, max_length=200)
    instrument_hash: str = Field(min_length=1, max_length=64)
    answers: dict[str, str | int] = Field(max_length=50)
