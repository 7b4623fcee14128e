"""Request and response bodies of the HTTP API (kept apart from the storage models).

Every request body refuses unknown fields, so a typo is an error rather than a
silently ignored setting.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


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
