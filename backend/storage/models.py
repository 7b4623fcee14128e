"""The study database: trials, one row per control tick (samples), and events.

Portable to SQLite and PostgreSQL (SQLAlchemy 2.0 declarative models). The
schema itself is created by the Alembic migrations under ``migrations/``; these
models are what the code reads and writes with, and a test checks that the two
agree.

Conventions, used by every table and the export codebook:

- Times of day (``started_at``, ``ended_at``, ``at``) are UTC. PostgreSQL
  stores ``timestamptz``; SQLite stores the UTC time as text
  ``YYYY-MM-DD HH:MM:SS.ffffff`` (no offset). Both read back as aware
  ``datetime`` objects in UTC (``UTCDateTime``). Loop times (``t``) are
  seconds on the control loop's clock.
- Non-finite floats are stored as NULL, on both databases. SQLite cannot keep
  NaN (it turns it into NULL itself) and the two databases disagree on
  infinities, so the writer maps every NaN and ±inf to NULL. In the samples
  this happens by design in two columns: ``theta_d`` is NULL when the angle is
  undefined (``a_out`` or ``a_user`` zero; NaN in ``Sample``), ``input_age``
  is NULL when there was no input at all (inf in ``Sample``). Elsewhere a NULL
  float means the value was not finite (never expected).
- Booleans are SQL booleans (INTEGER 0/1 on SQLite).
- JSON columns hold plain JSON; non-finite floats inside them become null.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Final

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Double,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.dialects import postgresql
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

TRIAL_STATUSES: Final = ("running", "ok", "aborted", "interrupted")
SESSION_STATUSES: Final = ("active", "completed")
ALPHA_MODES: Final = ("fixed", "dial")

#: Event kinds the backend emits; ``events.kind`` is free text so new kinds need no migration.
EVENT_KINDS: Final = (
    "alpha_change",
    "button",
    "grasp_start",
    "grasp_refused",
    "grasp_result",
    "estop",
    "stale_input",
    "lease_change",
    "input_rejected",
    "trial_start",
    "trial_end",
    # A robot driver's fault (the Gen3's), and the experimenter's explicit clearing of it.
    "robot_fault",
    "robot_faults_cleared",
    # The study runner (``session_id`` set): every step action, deviations included.
    "session_start",
    "step_action",
    "deviation",
    "tablet_paired",
    "survey_saved",
)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """An aware UTC ``datetime``: ``timestamptz`` on PostgreSQL, UTC text on SQLite.

    Binding a naive datetime is an error (it would be ambiguous); aware ones in
    any zone are converted to UTC. Results are always aware, in UTC.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        """Convert ``value`` to UTC (naive UTC on SQLite, which has no zones)."""
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"naive datetime {value!r}: give an aware one (UTC)")
        value = value.astimezone(dt.UTC)
        if dialect.name == "sqlite":
            return value.replace(tzinfo=None)
        return value

    def process_result_value(self, value: Any, dialect: Dialect) -> dt.datetime | None:
        """Read back as an aware datetime in UTC."""
        if value is None:
            return None
        if not isinstance(value, dt.datetime):  # pragma: no cover - driver returned text
            value = dt.datetime.fromisoformat(str(value))
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


#: JSON on SQLite, JSONB on PostgreSQL.
JSONType = JSON().with_variant(postgresql.JSONB(), "postgresql")


class Base(DeclarativeBase):
    """Declarative base of the SoA Lab tables."""


class Trial(Base):
    """One trial: what was asked (task, goal, alpha) and what happened (outcome, metrics).

    The metrics are computed by ``repository.finish_trial`` from the trial's
    samples and stay NULL while the trial runs. A trial run by the study
    runner names its session, the plan's ``phase`` and ``step`` (the step id),
    the perception round, its position in the pair and the round's delta, the
    attempt at that step, and what the experimenter confirmed; a trial
    started by hand from the panel has them NULL.
    """

    __tablename__ = "trials"
    __table_args__ = (
        CheckConstraint(
            "status IN ('running', 'ok', 'aborted', 'interrupted')", name="ck_trials_status"
        ),
        CheckConstraint("alpha_mode IN ('fixed', 'dial')", name="ck_trials_alpha_mode"),
        Index("ix_trials_status", "status"),
        Index("ix_trials_started_at", "started_at"),
        Index("ix_trials_session_id", "session_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    # What was asked.
    task: Mapped[str] = mapped_column(String(64))
    goal: Mapped[str] = mapped_column(String(64))
    alpha_mode: Mapped[str] = mapped_column(String(8))
    alpha_initial: Mapped[float] = mapped_column(Double)
    control_rate_hz: Mapped[float] = mapped_column(Double)
    robot: Mapped[str] = mapped_column(String(64))
    settings: Mapped[dict[str, Any]] = mapped_column(JSONType)
    session_id: Mapped[int | None] = mapped_column(
        Integer, ForeignKey("sessions.id", name="fk_trials_session_id"), nullable=True
    )
    phase: Mapped[str | None] = mapped_column(String(64), nullable=True)
    step: Mapped[str | None] = mapped_column(String(64), nullable=True)
    # What happened.
    started_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    ended_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    status: Mapped[str] = mapped_column(String(16), default="running")
    grasp_success: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    duration_s: Mapped[float | None] = mapped_column(Double, nullable=True)
    path_length_m: Mapped[float | None] = mapped_column(Double, nullable=True)
    alpha_mean: Mapped[float | None] = mapped_column(Double, nullable=True)
    alpha_std: Mapped[float | None] = mapped_column(Double, nullable=True)
    alpha_changes: Mapped[int | None] = mapped_column(Integer, nullable=True)
    theta_d_mean_rad: Mapped[float | None] = mapped_column(Double, nullable=True)
    samples_count: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # The plan's coordinates of a study trial (added with the study: after the rest, in
    # the order the migration appended them, which the export's columns keep).
    round: Mapped[int | None] = mapped_column(Integer, nullable=True)
    pair_position: Mapped[int | None] = mapped_column(Integer, nullable=True)
    delta: Mapped[float | None] = mapped_column(Double, nullable=True)
    alpha_shown: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    data_collection: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    attempt: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # What the experimenter confirmed (study trials): the success they accepted for the
    # step (NULL: not confirmed, e.g. re-run after an interruption).
    success_confirmed: Mapped[bool | None] = mapped_column(Boolean, nullable=True)


def _f() -> Mapped[float]:
    return mapped_column(Double, nullable=False)


def _fn() -> Mapped[float | None]:
    return mapped_column(Double, nullable=True)


def _b() -> Mapped[bool]:
    return mapped_column(Boolean, nullable=False)


class SampleRow(Base):
    """One control tick of one trial (``backend.control.sample.Sample``, flattened).

    Vectors become one column per component (``a_user_x`` ...); ``q1..q7`` and
    ``dq1..dq7`` are the joint angles (rad) and velocities (rad/s);
    ``v_measured_x/y/z`` (m/s), added later, come last. Float
    columns are nullable so a non-finite value can be kept as NULL; see the
    module docstring.
    """

    __tablename__ = "samples"

    trial_id: Mapped[int] = mapped_column(
        Integer, ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True
    )
    tick: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    t: Mapped[float | None] = _fn()
    alpha: Mapped[float | None] = _fn()
    joy_x: Mapped[float | None] = _fn()
    joy_y: Mapped[float | None] = _fn()
    joy_twist: Mapped[float | None] = _fn()
    grasp_button: Mapped[bool] = _b()
    input_age: Mapped[float | None] = _fn()
    a_user_x: Mapped[float | None] = _fn()
    a_user_y: Mapped[float | None] = _fn()
    a_user_z: Mapped[float | None] = _fn()
    a_robot_x: Mapped[float | None] = _fn()
    a_robot_y: Mapped[float | None] = _fn()
    a_robot_z: Mapped[float | None] = _fn()
    a_out_x: Mapped[float | None] = _fn()
    a_out_y: Mapped[float | None] = _fn()
    a_out_z: Mapped[float | None] = _fn()
    v_sent_x: Mapped[float | None] = _fn()
    v_sent_y: Mapped[float | None] = _fn()
    v_sent_z: Mapped[float | None] = _fn()
    theta_d: Mapped[float | None] = _fn()
    p_tcp_x: Mapped[float | None] = _fn()
    p_tcp_y: Mapped[float | None] = _fn()
    p_tcp_z: Mapped[float | None] = _fn()
    quat_tcp_w: Mapped[float | None] = _fn()
    quat_tcp_x: Mapped[float | None] = _fn()
    quat_tcp_y: Mapped[float | None] = _fn()
    quat_tcp_z: Mapped[float | None] = _fn()
    q1: Mapped[float | None] = _fn()
    q2: Mapped[float | None] = _fn()
    q3: Mapped[float | None] = _fn()
    q4: Mapped[float | None] = _fn()
    q5: Mapped[float | None] = _fn()
    q6: Mapped[float | None] = _fn()
    q7: Mapped[float | None] = _fn()
    dq1: Mapped[float | None] = _fn()
    dq2: Mapped[float | None] = _fn()
    dq3: Mapped[float | None] = _fn()
    dq4: Mapped[float | None] = _fn()
    dq5: Mapped[float | None] = _fn()
    dq6: Mapped[float | None] = _fn()
    dq7: Mapped[float | None] = _fn()
    gripper_opening: Mapped[float | None] = _fn()
    grasp_phase: Mapped[str] = mapped_column(String(16), nullable=False)
    stale_input: Mapped[bool] = _b()
    speed_limited: Mapped[bool] = _b()
    workspace_limited: Mapped[bool] = _b()
    goal_limited: Mapped[bool] = _b()
    estop: Mapped[bool] = _b()
    # Added by migration 0003 (appended, so after the rest; NULL in older samples).
    v_measured_x: Mapped[float | None] = _fn()
    v_measured_y: Mapped[float | None] = _fn()
    v_measured_z: Mapped[float | None] = _fn()


class Event(Base):
    """Something that happened at one instant: a button, an alpha change, an e-stop ...

    ``trial_id`` is NULL for events outside any trial (e.g. lease changes);
    ``session_id`` is set for the study runner's events (step actions, deviations);
    ``t`` is the loop time (s) when the event came from the loop, else NULL.
    """

    __tablename__ = "events"
    __table_args__ = (
        Index("ix_events_trial_id", "trial_id", "id"),
        Index("ix_events_at", "at"),
        Index("ix_events_kind", "kind"),
        Index("ix_events_session_id", "session_id", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    trial_id: Mapped[int | None] = mapped_column(
        Integer, ForeignKey("trials.id", ondelete="CASCADE"), nullable=True
    )
    session_id: Mapped[int | None] = mapped_column(
        Integer, ForeignKey("sessions.id", name="fk_events_session_id"), nullable=True
    )
    at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    t: Mapped[float | None] = mapped_column(Double, nullable=True)
    kind: Mapped[str] = mapped_column(String(32))
    detail: Mapped[dict[str, Any]] = mapped_column(JSONType)


class Participant(Base):
    """An enrolled participant: a pseudonymous code (no names, no contact details) and a plan.

    The plan is drawn from ``seed`` at enrolment and stored whole, with the
    generator and its version, so it never changes afterwards.
    """

    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("code", name="uq_participants_code"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    code: Mapped[str] = mapped_column(String(32))
    seed: Mapped[int] = mapped_column(BigInteger)
    plan_generator: Mapped[str] = mapped_column(String(64))
    plan_version: Mapped[int] = mapped_column(Integer)
    plan: Mapped[dict[str, Any]] = mapped_column(JSONType)
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)


class StudySession(Base):
    """One participant's run through their plan: where the guided runner stands.

    ``step_index`` is the current step of the participant's plan (its length
    once completed) and ``stage`` where that step is (see
    ``backend.study.runner``); ``attempt`` counts runs of the current step.
    ``trial_id`` is the step's newest trial, ``proposed_success`` what the robot
    reported for it. ``revision`` grows with every transition (a stale request
    is refused). The tablet's token is kept only as its SHA-256.
    """

    __tablename__ = "sessions"
    __table_args__ = (
        CheckConstraint("status IN ('active', 'completed')", name="ck_sessions_status"),
        Index("ix_sessions_participant_id", "participant_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    participant_id: Mapped[int] = mapped_column(
        Integer, ForeignKey("participants.id", name="fk_sessions_participant_id")
    )
    status: Mapped[str] = mapped_column(String(16), default="active")
    step_index: Mapped[int] = mapped_column(Integer, default=0)
    stage: Mapped[str] = mapped_column(String(16))
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    trial_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    proposed_success: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    paused: Mapped[bool] = mapped_column(Boolean, default=False)
    unblinded: Mapped[bool] = mapped_column(Boolean, default=False)
    revision: Mapped[int] = mapped_column(Integer, default=0)
    tablet_token_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    tablet_paired_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    started_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    ended_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)


class SurveyResponse(Base):
    """One answered item (long format): raw and scored, with its instrument's hash and position.

    ``raw`` is the option value given (``"4"``, ``"first"``, ``"declined"``);
    ``score`` the scored value of Likert items (reverse-coded items as 6 - raw),
    NULL for choice items and declined answers. ``trial_id`` is the trial the
    answer is about (perception test: the round's second trial).
    """

    __tablename__ = "survey_responses"
    __table_args__ = (
        UniqueConstraint("session_id", "step", "item", name="uq_survey_responses_item"),
        Index("ix_survey_responses_session_id", "session_id", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[int] = mapped_column(
        Integer, ForeignKey("sessions.id", name="fk_survey_responses_session_id")
    )
    step: Mapped[str] = mapped_column(String(64))
    round: Mapped[int | None] = mapped_column(Integer, nullable=True)
    trial_id: Mapped[int | None] = mapped_column(
        Integer, ForeignKey("trials.id", name="fk_survey_responses_trial_id"), nullable=True
    )
    instrument: Mapped[str] = mapped_column(String(32))
    instrument_hash: Mapped[str] = mapped_column(String(16))
    item: Mapped[str] = mapped_column(String(32))
    item_position: Mapped[int] = mapped_column(Integer)
    raw: Mapped[str] = mapped_column(String(64))
    score: Mapped[float | None] = mapped_column(Double, nullable=True)
    answered_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)


#: Column names of ``samples``, in table order (the order of the writer's tuples and the CSV).
SAMPLE_COLUMNS: Final[tuple[str, ...]] = tuple(c.name for c in SampleRow.__table__.columns)
#: Column names of ``trials`` and ``events``, in table order.
TRIAL_COLUMNS: Final[tuple[str, ...]] = tuple(c.name for c in Trial.__table__.columns)
EVENT_COLUMNS: Final[tuple[str, ...]] = tuple(c.name for c in Event.__table__.columns)
PARTICIPANT_COLUMNS: Final[tuple[str, ...]] = tuple(c.name for c in Participant.__table__.columns)
SESSION_COLUMNS: Final[tuple[str, ...]] = tuple(c.name for c in StudySession.__table__.columns)
SURVEY_RESPONSE_COLUMNS: Final[tuple[str, ...]] = tuple(
    c.name for c in SurveyResponse.__table__.columns
)
