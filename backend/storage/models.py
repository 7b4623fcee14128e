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
from enum import StrEnum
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
    false,
)
from sqlalchemy.dialects import postgresql
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from backend.storage.measures import CHANGE_PAUSE_S, PERCEPTIBLE_RANGE
from backend.vocabulary import (
    AlphaCap,
    AlphaMode,
    EventKind,
    GoalSource,
    GraspPhase,
    SessionStage,
    SessionStatus,
    StudyPhase,
    TrialStatus,
)

TRIAL_STATUSES: Final = tuple(TrialStatus)
SESSION_STATUSES: Final = tuple(SessionStatus)
ALPHA_MODES: Final = tuple(AlphaMode)
#: Event kinds the backend emits; ``events.kind`` is free text so new kinds need no migration.
EVENT_KINDS: Final = tuple(EventKind)


def _in(column: str, values: type[StrEnum]) -> str:
    """A check constraint's text: ``column`` holds one of the enum's values."""
    return f"{column} IN ({', '.join(repr(str(v)) for v in values)})"


def _doc(*, doc: str, unit: str = "", values: type[StrEnum] | None = None) -> dict[str, Any]:
    """A column's ``info``: what it means and its unit, for the export's codebook.

    ``unit`` is "1" for a dimensionless number, "" for none (ids, text, flags);
    ``values`` is the vocabulary of a categorical column (``backend.vocabulary``).
    """
    return {"doc": doc, "unit": unit, "values": values}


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
        CheckConstraint(_in("status", TrialStatus), name="ck_trials_status"),
        CheckConstraint(_in("alpha_mode", AlphaMode), name="ck_trials_alpha_mode"),
        Index("ix_trials_status", "status"),
        Index("ix_trials_started_at", "started_at"),
        Index("ix_trials_session_id", "session_id"),
    )

    id: Mapped[int] = mapped_column(
        Integer, primary_key=True, autoincrement=True, info=_doc(doc="trial id")
    )
    # What was asked.
    task: Mapped[str] = mapped_column(String(64), info=_doc(doc="task (object to grasp)"))
    goal: Mapped[str] = mapped_column(String(64), info=_doc(doc="goal pose name"))
    alpha_mode: Mapped[str] = mapped_column(
        String(8),
        info=_doc(
            doc=(
                "alpha condition, with alpha_initial: fixed (alpha set by the "
                "protocol, alpha_initial throughout) or dial (the participant's dial, "
                "starting at alpha_initial)"
            ),
            values=AlphaMode,
        ),
    )
    alpha_initial: Mapped[float] = mapped_column(
        Double,
        info=_doc(
            doc=(
                "alpha condition, with alpha_mode: the fixed alpha, or where the dial"
                " starts; in [0, 1]"
            ),
            unit="1",
        ),
    )
    control_rate_hz: Mapped[float] = mapped_column(
        Double, info=_doc(doc="control loop rate", unit="Hz")
    )
    robot: Mapped[str] = mapped_column(String(64), info=_doc(doc="robot driver name"))
    settings: Mapped[dict[str, Any]] = mapped_column(
        JSONType, info=_doc(doc="every setting in force for the trial")
    )
    session_id: Mapped[int | None] = mapped_column(
        Integer,
        ForeignKey("sessions.id", name="fk_trials_session_id"),
        nullable=True,
        info=_doc(
            doc=(
                "study session (sessions.csv id); empty = trial started by hand, outside a session"
            )
        ),
    )
    phase: Mapped[str | None] = mapped_column(
        String(64),
        nullable=True,
        info=_doc(
            doc="study protocol phase; empty outside a session",
            values=StudyPhase,
        ),
    )
    step: Mapped[str | None] = mapped_column(
        String(64),
        nullable=True,
        info=_doc(
            doc=("study plan step id, e.g. perception/round-2/trial-1; empty outside a session")
        ),
    )
    # What happened.
    started_at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, info=_doc(doc="wall-clock start", unit="UTC")
    )
    ended_at: Mapped[dt.datetime | None] = mapped_column(
        UTCDateTime,
        nullable=True,
        info=_doc(
            doc="wall-clock end; empty while running or when interrupted by a crash", unit="UTC"
        ),
    )
    status: Mapped[str] = mapped_column(
        String(16),
        default=TrialStatus.RUNNING,
        info=_doc(
            doc="where the trial stands (interrupted: cut by a crash or a shutdown)",
            values=TrialStatus,
        ),
    )
    grasp_success: Mapped[bool | None] = mapped_column(
        Boolean,
        nullable=True,
        info=_doc(
            doc=(
                "the twin's verdict: the object was held by both finger pads and rose"
                " with the lift (1), not (0); empty = no grasp verdict. The study's "
                "verdict is success_confirmed; the paper's criterion is "
                "grasp_success_first_close"
            )
        ),
    )
    duration_s: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(doc="loop time from the first to the last sample", unit="s"),
    )
    path_length_m: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(
            doc=(
                "TCP path length of the whole trial: sum of |Δp_tcp| between "
                "consecutive samples, the robot's grasp motion (approach and lift) "
                "included"
            ),
            unit="m",
        ),
    )
    alpha_mean: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(doc="mean alpha over the samples (exact when constant)", unit="1"),
    )
    alpha_std: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(
            doc=(
                "population standard deviation of alpha over the samples; exactly 0 "
                "when alpha never changed"
            ),
            unit="1",
        ),
    )
    alpha_changes: Mapped[int | None] = mapped_column(
        Integer,
        nullable=True,
        info=_doc(
            doc=(
                "changes of alpha as a person makes them: a sample whose alpha "
                "differs from the previous one is a changed sample, and a run of "
                f"changed samples with pauses of at most {CHANGE_PAUSE_S} s between "
                "them is one change"
            ),
            unit="count",
        ),
    )
    theta_d_mean_rad: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(
            doc=("mean theta_d over the samples where it is defined (empty theta_d skipped)"),
            unit="rad",
        ),
    )
    samples_count: Mapped[int | None] = mapped_column(
        Integer,
        nullable=True,
        info=_doc(
            doc=(
                "samples of the trial proper; this and every metric above leave out the"
                " ticks before the start (samples.before_start)"
            ),
            unit="count",
        ),
    )
    # The plan's coordinates of a study trial (added with the study: after the rest, in
    # the order the migration appended them, which the export's columns keep).
    round: Mapped[int | None] = mapped_column(
        Integer, nullable=True, info=_doc(doc="perception test round, 1-5; empty outside the test")
    )
    pair_position: Mapped[int | None] = mapped_column(
        Integer,
        nullable=True,
        info=_doc(
            doc=(
                "position in the perception round's pair: 1 = first, 2 = second "
                "trial; empty outside the test"
            )
        ),
    )
    delta: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(
            doc=(
                "the perception round's Δ = |alpha of the first − alpha of the second"
                " trial|; empty outside the test"
            ),
            unit="1",
        ),
    )
    alpha_shown: Mapped[bool | None] = mapped_column(
        Boolean, nullable=True, info=_doc(doc="alpha was shown on the participant's display")
    )
    data_collection: Mapped[bool | None] = mapped_column(
        Boolean, nullable=True, info=_doc(doc="a recorded trial of the preference study")
    )
    attempt: Mapped[int | None] = mapped_column(
        Integer,
        nullable=True,
        info=_doc(
            doc=(
                "run of this plan step, from 1 (repeats and re-runs after an interruption count up)"
            ),
            unit="count",
        ),
    )
    # What the experimenter confirmed (study trials): the success they accepted for the
    # step (NULL: not confirmed, e.g. re-run after an interruption).
    success_confirmed: Mapped[bool | None] = mapped_column(
        Boolean,
        nullable=True,
        info=_doc(
            doc=(
                "grasp success the experimenter accepted for the step, 1/0; empty = "
                "not accepted (e.g. interrupted and re-run) or not a study trial"
            )
        ),
    )
    # The measures added by migration 0004 (``backend.storage.measures``), and the
    # robot's verdict by the paper's criterion (the object between the fingers after
    # the first closing) beside ``grasp_success`` (held and rose).
    alpha_start: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(doc="alpha at the trial's start (its first sample)", unit="1"),
    )
    alpha_min: Mapped[float | None] = mapped_column(
        Double, nullable=True, info=_doc(doc="smallest alpha over the samples", unit="1")
    )
    alpha_max: Mapped[float | None] = mapped_column(
        Double, nullable=True, info=_doc(doc="largest alpha over the samples", unit="1")
    )
    alpha_final: Mapped[float | None] = mapped_column(
        Double, nullable=True, info=_doc(doc="alpha at the trial's end (its last sample)", unit="1")
    )
    alpha_perceptible_change: Mapped[bool | None] = mapped_column(
        Boolean,
        nullable=True,
        info=_doc(
            doc=(
                f"alpha_max − alpha_min ≥ {PERCEPTIBLE_RANGE} (the smallest Δ the paper "
                "found perceived), 1/0"
            )
        ),
    )
    path_length_to_grasp_m: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(
            doc=(
                "TCP path length until the grasp started (the grasp button; the "
                "robot's own approach and lift left out): the participant's own "
                "trajectory, the length the paper's RQ3 relates to the sense of "
                "agency. The whole path_length_m when no grasp started"
            ),
            unit="m",
        ),
    )
    grasp_success_first_close: Mapped[bool | None] = mapped_column(
        Boolean,
        nullable=True,
        info=_doc(
            doc=(
                "the paper's criterion: the object was inside the gripper (both "
                "finger pads pressing on it) after its first closing (1), not (0); "
                "empty = the gripper did not close, or a trial recorded before this "
                "was measured"
            )
        ),
    )
    # The assistance options added by migration 0006 (beyond the paper): the agency cap
    # on alpha and goal inference. A trial recorded before has the defaults (none, known).
    alpha_cap: Mapped[str] = mapped_column(
        String(16),
        default=AlphaCap.NONE,
        server_default=AlphaCap.NONE.value,
        info=_doc(
            doc=(
                "what may lower the requested alpha: none, or agency_cap (each tick the "
                "largest alpha not above the requested keeping theta_d <= theta_max_rad; "
                "samples.alpha_used is what ran)"
            ),
            values=AlphaCap,
        ),
    )
    theta_max_rad: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(doc="the agency cap's bound on theta_d; empty without the cap", unit="rad"),
    )
    goal_source: Mapped[str] = mapped_column(
        String(16),
        default=GoalSource.KNOWN,
        server_default=GoalSource.KNOWN.value,
        info=_doc(
            doc=(
                "where the robot's goal came from: known (the trial's goal, as the paper) "
                "or inferred from the joystick among goal_candidates"
            ),
            values=GoalSource,
        ),
    )
    goal_candidates: Mapped[str | None] = mapped_column(
        String(200),
        nullable=True,
        info=_doc(
            doc=(
                "the candidate goals of goal inference as task/goal names separated by "
                "spaces, in the order of samples.goal_posterior_1..3; empty when known"
            )
        ),
    )
    goal_threshold: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(
            doc=(
                "posterior the most likely candidate must pass before the robot assists"
                " toward it; empty when the goal is known"
            ),
            unit="1",
        ),
    )


def _fn(*, info: dict[str, Any]) -> Mapped[float | None]:
    return mapped_column(Double, nullable=True, info=info)


def _b(*, info: dict[str, Any]) -> Mapped[bool]:
    return mapped_column(Boolean, nullable=False, info=info)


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
        Integer,
        ForeignKey("trials.id", ondelete="CASCADE"),
        primary_key=True,
        info=_doc(doc="trial (trials.csv id)"),
    )
    tick: Mapped[int] = mapped_column(
        Integer,
        primary_key=True,
        autoincrement=False,
        info=_doc(
            doc=(
                "control tick index within the trial, from 0 at the start; ticks before"
                " the start (before_start) are numbered -n..-1"
            ),
            unit="tick",
        ),
    )
    t: Mapped[float | None] = _fn(
        info=_doc(doc="loop time of the tick (control loop clock)", unit="s")
    )
    alpha: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "arbitration weight in [0, 1]: a_out = alpha·a_robot + "
                "(1−alpha)·a_user (directions); fixed or the participant's dial"
            ),
            unit="1",
        )
    )
    joy_x: Mapped[float | None] = _fn(
        info=_doc(doc="joystick left/right axis in [-1, 1], right positive", unit="1")
    )
    joy_y: Mapped[float | None] = _fn(
        info=_doc(doc="joystick forward/back axis in [-1, 1], away positive", unit="1")
    )
    joy_twist: Mapped[float | None] = _fn(
        info=_doc(doc="joystick twist in [-1, 1], positive raises the TCP", unit="1")
    )
    grasp_button: Mapped[bool] = _b(info=_doc(doc="grasp button held (1) at this tick"))
    input_age: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "age of the input used at this tick; empty = no input received yet (infinite age)"
            ),
            unit="s",
        )
    )
    a_user_x: Mapped[float | None] = _fn(
        info=_doc(
            doc="user's commanded TCP velocity (joystick), base frame, x component", unit="m/s"
        )
    )
    a_user_y: Mapped[float | None] = _fn(
        info=_doc(
            doc="user's commanded TCP velocity (joystick), base frame, y component", unit="m/s"
        )
    )
    a_user_z: Mapped[float | None] = _fn(
        info=_doc(
            doc="user's commanded TCP velocity (joystick), base frame, z component", unit="m/s"
        )
    )
    a_robot_x: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "robot's autonomous TCP velocity command (toward the goal), base frame, x component"
            ),
            unit="m/s",
        )
    )
    a_robot_y: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "robot's autonomous TCP velocity command (toward the goal), base frame, y component"
            ),
            unit="m/s",
        )
    )
    a_robot_z: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "robot's autonomous TCP velocity command (toward the goal), base frame, z component"
            ),
            unit="m/s",
        )
    )
    a_out_x: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "TCP velocity command after arbitration, goal rule and safety limits,"
                " base frame, x component"
            ),
            unit="m/s",
        )
    )
    a_out_y: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "TCP velocity command after arbitration, goal rule and safety limits,"
                " base frame, y component"
            ),
            unit="m/s",
        )
    )
    a_out_z: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "TCP velocity command after arbitration, goal rule and safety limits,"
                " base frame, z component"
            ),
            unit="m/s",
        )
    )
    v_sent_x: Mapped[float | None] = _fn(
        info=_doc(
            doc=("TCP velocity the driver reports it actually sent, base frame, x component"),
            unit="m/s",
        )
    )
    v_sent_y: Mapped[float | None] = _fn(
        info=_doc(
            doc=("TCP velocity the driver reports it actually sent, base frame, y component"),
            unit="m/s",
        )
    )
    v_sent_z: Mapped[float | None] = _fn(
        info=_doc(
            doc=("TCP velocity the driver reports it actually sent, base frame, z component"),
            unit="m/s",
        )
    )
    theta_d: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "disagreement angle between a_out and a_user, atan2(|a_out×a_user|, "
                "a_out·a_user); empty = undefined (either is zero)"
            ),
            unit="rad",
        )
    )
    p_tcp_x: Mapped[float | None] = _fn(info=_doc(doc="TCP position, base frame, x", unit="m"))
    p_tcp_y: Mapped[float | None] = _fn(info=_doc(doc="TCP position, base frame, y", unit="m"))
    p_tcp_z: Mapped[float | None] = _fn(info=_doc(doc="TCP position, base frame, z", unit="m"))
    quat_tcp_w: Mapped[float | None] = _fn(
        info=_doc(doc="TCP orientation quaternion (w, x, y, z), w", unit="1")
    )
    quat_tcp_x: Mapped[float | None] = _fn(
        info=_doc(doc="TCP orientation quaternion (w, x, y, z), x", unit="1")
    )
    quat_tcp_y: Mapped[float | None] = _fn(
        info=_doc(doc="TCP orientation quaternion (w, x, y, z), y", unit="1")
    )
    quat_tcp_z: Mapped[float | None] = _fn(
        info=_doc(doc="TCP orientation quaternion (w, x, y, z), z", unit="1")
    )
    q1: Mapped[float | None] = _fn(info=_doc(doc="arm joint 1 angle", unit="rad"))
    q2: Mapped[float | None] = _fn(info=_doc(doc="arm joint 2 angle", unit="rad"))
    q3: Mapped[float | None] = _fn(info=_doc(doc="arm joint 3 angle", unit="rad"))
    q4: Mapped[float | None] = _fn(info=_doc(doc="arm joint 4 angle", unit="rad"))
    q5: Mapped[float | None] = _fn(info=_doc(doc="arm joint 5 angle", unit="rad"))
    q6: Mapped[float | None] = _fn(info=_doc(doc="arm joint 6 angle", unit="rad"))
    q7: Mapped[float | None] = _fn(info=_doc(doc="arm joint 7 angle", unit="rad"))
    dq1: Mapped[float | None] = _fn(info=_doc(doc="arm joint 1 velocity", unit="rad/s"))
    dq2: Mapped[float | None] = _fn(info=_doc(doc="arm joint 2 velocity", unit="rad/s"))
    dq3: Mapped[float | None] = _fn(info=_doc(doc="arm joint 3 velocity", unit="rad/s"))
    dq4: Mapped[float | None] = _fn(info=_doc(doc="arm joint 4 velocity", unit="rad/s"))
    dq5: Mapped[float | None] = _fn(info=_doc(doc="arm joint 5 velocity", unit="rad/s"))
    dq6: Mapped[float | None] = _fn(info=_doc(doc="arm joint 6 velocity", unit="rad/s"))
    dq7: Mapped[float | None] = _fn(info=_doc(doc="arm joint 7 velocity", unit="rad/s"))
    gripper_opening: Mapped[float | None] = _fn(
        info=_doc(doc="distance between the gripper's finger pads", unit="m")
    )
    grasp_phase: Mapped[str] = mapped_column(
        String(16),
        nullable=False,
        info=_doc(
            doc="where the grasp action stands (approach, close and lift run it)",
            values=GraspPhase,
        ),
    )
    stale_input: Mapped[bool] = _b(
        info=_doc(doc="newest input older than the timeout or absent: zero command")
    )
    speed_limited: Mapped[bool] = _b(info=_doc(doc="the speed limit scaled the command down"))
    workspace_limited: Mapped[bool] = _b(
        info=_doc(doc="the workspace box removed part of the command")
    )
    goal_limited: Mapped[bool] = _b(
        info=_doc(doc="the goal rule (slow down, stop at the goal) changed the command")
    )
    estop: Mapped[bool] = _b(info=_doc(doc="the emergency stop was engaged: zero command"))
    before_start: Mapped[bool] = mapped_column(
        Boolean,
        nullable=False,
        default=False,
        server_default=false(),
        info=_doc(
            doc=(
                "the tick came after the trial was armed and before it started (the dial is"
                " live, the arm holds still); such ticks are numbered -n..-1, the trial"
                " proper from 0; trial metrics leave them out"
            )
        ),
    )
    # Appended by migration 0005, so after the rest (NULL in older samples).
    v_measured_x: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "TCP velocity the robot measured at the start of the tick, base frame, x"
                " component; empty in samples recorded before migration 0005"
            ),
            unit="m/s",
        )
    )
    v_measured_y: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "TCP velocity the robot measured at the start of the tick, base frame, y"
                " component; empty in samples recorded before migration 0005"
            ),
            unit="m/s",
        )
    )
    v_measured_z: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "TCP velocity the robot measured at the start of the tick, base frame, z"
                " component; empty in samples recorded before migration 0005"
            ),
            unit="m/s",
        )
    )
    # Appended by migration 0006 (assistance beyond the paper).
    alpha_used: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "alpha Eq. 1 ran with: the requested alpha (column alpha), or lower where "
                "the agency cap bound; empty in samples recorded before migration 0006"
            ),
            unit="1",
        )
    )
    alpha_capped: Mapped[bool] = mapped_column(
        Boolean,
        nullable=False,
        default=False,
        server_default=false(),
        info=_doc(doc="the agency cap bound: alpha_used is below the requested alpha"),
    )
    goal_posterior_1: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "goal inference: posterior of the trial's first candidate goal "
                "(trials.goal_candidates); empty when the goal is known"
            ),
            unit="1",
        )
    )
    goal_posterior_2: Mapped[float | None] = _fn(
        info=_doc(doc="goal inference: posterior of the second candidate goal", unit="1")
    )
    goal_posterior_3: Mapped[float | None] = _fn(
        info=_doc(
            doc="goal inference: posterior of the third candidate goal; empty with two",
            unit="1",
        )
    )
    goal_inferred: Mapped[int | None] = mapped_column(
        Integer,
        nullable=True,
        info=_doc(
            doc=(
                "goal inference: the candidate (1-3) the robot assisted toward; empty while "
                "none passed the threshold (a_robot zero) or when the goal is known"
            )
        ),
    )

    # Appended by migration 0007: the task object's pose, for the replay (NULL when the
    # driver does not know it, as on the real arm, and in samples recorded before).
    object_x: Mapped[float | None] = _fn(
        info=_doc(
            doc=(
                "the task object's centre, base frame, x; empty when the robot driver does "
                "not know it (the real arm) or in samples recorded before migration 0007"
            ),
            unit="m",
        )
    )
    object_y: Mapped[float | None] = _fn(
        info=_doc(doc="the task object's centre, base frame, y; empty as object_x", unit="m")
    )
    object_z: Mapped[float | None] = _fn(
        info=_doc(doc="the task object's centre, base frame, z; empty as object_x", unit="m")
    )
    object_quat_w: Mapped[float | None] = _fn(
        info=_doc(
            doc="the task object's orientation quaternion (w, x, y, z), w; empty as object_x",
            unit="1",
        )
    )
    object_quat_x: Mapped[float | None] = _fn(
        info=_doc(doc="the task object's orientation quaternion, x; empty as object_x", unit="1")
    )
    object_quat_y: Mapped[float | None] = _fn(
        info=_doc(doc="the task object's orientation quaternion, y; empty as object_x", unit="1")
    )
    object_quat_z: Mapped[float | None] = _fn(
        info=_doc(doc="the task object's orientation quaternion, z; empty as object_x", unit="1")
    )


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

    id: Mapped[int] = mapped_column(
        Integer,
        primary_key=True,
        autoincrement=True,
        info=_doc(doc="event id (increasing in the order events were stored)"),
    )
    trial_id: Mapped[int | None] = mapped_column(
        Integer,
        ForeignKey("trials.id", ondelete="CASCADE"),
        nullable=True,
        info=_doc(doc="trial, empty for events outside a trial"),
    )
    session_id: Mapped[int | None] = mapped_column(
        Integer,
        ForeignKey("sessions.id", name="fk_events_session_id"),
        nullable=True,
        info=_doc(
            doc=(
                "study session of the study runner's events (step actions, "
                "deviations, ...); empty otherwise"
            )
        ),
    )
    at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, info=_doc(doc="wall-clock time of the event", unit="UTC")
    )
    t: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(doc="loop time of the event, empty when not from the loop", unit="s"),
    )
    kind: Mapped[str] = mapped_column(
        String(32),
        info=_doc(
            doc=(
                "what the event records (deviation: a re-run, skip, repeat or "
                "correction of the plan, with its reason in detail)"
            ),
            values=EventKind,
        ),
    )
    detail: Mapped[dict[str, Any]] = mapped_column(JSONType, info=_doc(doc="kind-specific details"))


class Participant(Base):
    """An enrolled participant: a pseudonymous code (no names, no contact details) and a plan.

    The plan is drawn from ``seed`` at enrolment and stored whole, with the
    generator and its version, so it never changes afterwards.
    """

    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("code", name="uq_participants_code"),)

    id: Mapped[int] = mapped_column(
        Integer,
        primary_key=True,
        autoincrement=True,
        info=_doc(doc="participant id (sessions.csv participant_id)"),
    )
    code: Mapped[str] = mapped_column(
        String(32), info=_doc(doc="pseudonymous participant code (no name, no contact)")
    )
    seed: Mapped[int] = mapped_column(
        BigInteger, info=_doc(doc="seed the participant's plan was drawn from")
    )
    plan_generator: Mapped[str] = mapped_column(
        String(64), info=_doc(doc="generator that drew the plan from the seed")
    )
    plan_version: Mapped[int] = mapped_column(
        Integer, info=_doc(doc="version of the plan generator")
    )
    plan: Mapped[dict[str, Any]] = mapped_column(
        JSONType,
        info=_doc(
            doc=(
                "the plan drawn from seed, whole (JSON; not exported: the plan's rows"
                " are the trials and perception.csv)"
            )
        ),
    )
    notes: Mapped[str] = mapped_column(
        Text, default="", info=_doc(doc="the experimenter's notes (never exported)")
    )
    created_at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, info=_doc(doc="enrolment time", unit="UTC")
    )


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
        CheckConstraint(_in("status", SessionStatus), name="ck_sessions_status"),
        Index("ix_sessions_participant_id", "participant_id"),
    )

    id: Mapped[int] = mapped_column(
        Integer,
        primary_key=True,
        autoincrement=True,
        info=_doc(doc="session id: one participant's run through their plan"),
    )
    participant_id: Mapped[int] = mapped_column(
        Integer,
        ForeignKey("participants.id", name="fk_sessions_participant_id"),
        info=_doc(doc="participant (participants.csv id)"),
    )
    status: Mapped[str] = mapped_column(
        String(16),
        default=SessionStatus.ACTIVE,
        info=_doc(doc="whether the session runs", values=SessionStatus),
    )
    step_index: Mapped[int] = mapped_column(
        Integer,
        default=0,
        info=_doc(
            doc=(
                "index of the current step in the participant's plan, from 0 (the "
                "plan's length once completed)"
            )
        ),
    )
    stage: Mapped[str] = mapped_column(
        String(16),
        info=_doc(
            doc="where the current step stands (see the study runner)",
            values=SessionStage,
        ),
    )
    attempt: Mapped[int] = mapped_column(
        Integer, default=1, info=_doc(doc="run of the current step, from 1", unit="count")
    )
    trial_id: Mapped[int | None] = mapped_column(
        Integer, nullable=True, info=_doc(doc="the current step's newest trial; empty = none")
    )
    proposed_success: Mapped[bool | None] = mapped_column(
        Boolean,
        nullable=True,
        info=_doc(
            doc=(
                "grasp success the robot reported for that trial, awaiting the "
                "experimenter's confirmation; empty = none"
            )
        ),
    )
    paused: Mapped[bool] = mapped_column(
        Boolean, default=False, info=_doc(doc="the session is paused")
    )
    unblinded: Mapped[bool] = mapped_column(
        Boolean,
        default=False,
        info=_doc(doc="the experimenter's view shows the hidden alpha (a logged deviation)"),
    )
    revision: Mapped[int] = mapped_column(
        Integer, default=0, info=_doc(doc="transitions so far", unit="count")
    )
    tablet_token_sha256: Mapped[str | None] = mapped_column(
        String(64),
        nullable=True,
        info=_doc(doc="SHA-256 of the paired tablet's token (never exported: a credential)"),
    )
    tablet_paired_at: Mapped[dt.datetime | None] = mapped_column(
        UTCDateTime, nullable=True, info=_doc(doc="tablet paired; empty = not paired", unit="UTC")
    )
    started_at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, info=_doc(doc="session start", unit="UTC")
    )
    updated_at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, info=_doc(doc="last transition", unit="UTC")
    )
    ended_at: Mapped[dt.datetime | None] = mapped_column(
        UTCDateTime, nullable=True, info=_doc(doc="session end; empty while active", unit="UTC")
    )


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

    id: Mapped[int] = mapped_column(
        Integer,
        primary_key=True,
        autoincrement=True,
        info=_doc(doc="response id (one answered item)"),
    )
    session_id: Mapped[int] = mapped_column(
        Integer,
        ForeignKey("sessions.id", name="fk_survey_responses_session_id"),
        info=_doc(doc="session (sessions.csv id)"),
    )
    step: Mapped[str] = mapped_column(
        String(64),
        info=_doc(
            doc=("plan step id of the survey, e.g. demographics/survey, perception/round-3/survey")
        ),
    )
    round: Mapped[int | None] = mapped_column(
        Integer, nullable=True, info=_doc(doc="perception test round, 1-5; empty for demographics")
    )
    trial_id: Mapped[int | None] = mapped_column(
        Integer,
        ForeignKey("trials.id", name="fk_survey_responses_trial_id"),
        nullable=True,
        info=_doc(
            doc=(
                "trial the answer is about (perception and soa: the round's second "
                "trial); empty for demographics"
            )
        ),
    )
    instrument: Mapped[str] = mapped_column(
        String(32), info=_doc(doc="questionnaire: demographics, perception, soa")
    )
    instrument_hash: Mapped[str] = mapped_column(
        String(16),
        info=_doc(
            doc=(
                "first 16 hex digits of SHA-256 of the instrument's wording as shown "
                "(any change of wording changes it)"
            )
        ),
    )
    item: Mapped[str] = mapped_column(
        String(32),
        info=_doc(
            doc=(
                "item id, per instrument: demographics: age_range, gender, "
                "race_ethnicity; perception: more_assistance; soa: obey, control, "
                "intended, movement"
            )
        ),
    )
    item_position: Mapped[int] = mapped_column(
        Integer, info=_doc(doc="position of the item on its screen, from 1")
    )
    raw: Mapped[str] = mapped_column(
        String(64),
        info=_doc(
            doc=(
                "answer as given (the option's value): 1-5 for soa, "
                "first/second/equal for perception, a category or declined for "
                "demographics"
            )
        ),
    )
    score: Mapped[float | None] = mapped_column(
        Double,
        nullable=True,
        info=_doc(
            doc=(
                "Likert score 1-5, reverse-coded items (soa intended) as 6 − raw; "
                "empty for choice items and declined answers"
            ),
            unit="1",
        ),
    )
    answered_at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, info=_doc(doc="when the answer was saved", unit="UTC")
    )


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
