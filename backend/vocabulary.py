"""Every categorical value the database stores and the export writes: one ``StrEnum`` each.

The writers (control service, study runner and service, repository) use these
members; the database's check constraints and the export's codebook are made
from them, so a value is defined once. A member is a ``str`` equal to its
value: ``TrialStatus.OK == "ok"``. The samples' grasp phases are the twin's
``GraspPhase`` (``sim.grasp_phase``), re-exported here.

Values stay stable: an export names them, and an analysis of an old export
reads them. Adding a member needs no migration except where a check
constraint lists the values (``trials.status``, ``trials.alpha_mode``,
``sessions.status``).
"""

from __future__ import annotations

from enum import StrEnum

from sim.grasp_phase import GraspPhase

__all__ = [
    "AlphaCap",
    "AlphaMode",
    "EventKind",
    "GoalSource",
    "GraspPhase",
    "PerceptionAnswer",
    "SessionStage",
    "SessionStatus",
    "StudyPhase",
    "TrialStatus",
]


class TrialStatus(StrEnum):
    """Where a trial stands (``trials.status``)."""

    RUNNING = "running"
    OK = "ok"  # ended normally: the grasp action finished, or the experimenter stopped it
    ABORTED = "aborted"
    INTERRUPTED = "interrupted"  # cut by a crash or a shutdown


class AlphaMode(StrEnum):
    """How alpha is set in a trial (``trials.alpha_mode``)."""

    FIXED = "fixed"  # set by the protocol: alpha_initial throughout
    DIAL = "dial"  # the participant's dial, starting at alpha_initial


class AlphaCap(StrEnum):
    """What may lower the requested alpha in a trial (``trials.alpha_cap``)."""

    NONE = "none"  # alpha is used as requested
    #: Each tick, the largest alpha not above the requested keeping theta_d <= theta_max.
    AGENCY_CAP = "agency_cap"


class GoalSource(StrEnum):
    """Where the robot's goal comes from in a trial (``trials.goal_source``)."""

    KNOWN = "known"  # the trial's goal, as the paper
    INFERRED = "inferred"  # inferred from the joystick among candidate goals


class EventKind(StrEnum):
    """What an event records (``events.kind``)."""

    ALPHA_CHANGE = "alpha_change"
    BUTTON = "button"
    GRASP_PHASE = "grasp_phase"  # the grasp action entered approach, close or lift
    GRASP_RESULT = "grasp_result"  # the grasp action ended: succeeded or failed
    GRASP_REFUSED = "grasp_refused"  # a grasp press whose path would leave the workspace box
    ESTOP = "estop"
    STALE_INPUT = "stale_input"
    LEASE_CHANGE = "lease_change"
    INPUT_REJECTED = "input_rejected"
    TRIAL_START = "trial_start"
    TRIAL_END = "trial_end"
    # A robot driver's fault (the Gen3's), and the experimenter's explicit clearing of it.
    ROBOT_FAULT = "robot_fault"
    ROBOT_FAULTS_CLEARED = "robot_faults_cleared"
    # The study runner's (``session_id`` set): every step action, deviations included.
    SESSION_START = "session_start"
    STEP_ACTION = "step_action"
    DEVIATION = "deviation"  # a re-run, skip, repeat or correction of the plan, with a reason
    TABLET_PAIRED = "tablet_paired"
    SURVEY_SAVED = "survey_saved"


class SessionStatus(StrEnum):
    """Whether a session runs (``sessions.status``)."""

    ACTIVE = "active"
    COMPLETED = "completed"


class SessionStage(StrEnum):
    """Where a session's current step stands (``sessions.stage``; see ``backend.study.runner``)."""

    READY = "ready"
    RUNNING = "running"
    REVIEW = "review"
    CONFIRMED = "confirmed"
    INTERRUPTED = "interrupted"
    AWAITING_TABLET = "awaiting_tablet"
    DONE = "done"


class StudyPhase(StrEnum):
    """The study protocol's phases, in protocol order (``trials.phase``)."""

    DEMOGRAPHICS = "demographics"
    TELEOP_TRAINING = "teleop_training"
    ASSIST_TRAINING = "assist_training"
    PERCEPTION = "perception"
    FINAL_TRAINING = "final_training"
    PREFERENCE = "preference"


class PerceptionAnswer(StrEnum):
    """ "Which trial had more assistance?": the perception test's answers."""

    FIRST = "first"
    SECOND = "second"
    EQUAL = "equal"


def checked(vocabulary: type[StrEnum], value: str) -> str:
    """``value`` as the plain ``str`` of a member of ``vocabulary``; ValueError if it is none.

    The writers call it on every categorical value they store, so a value outside
    its vocabulary (one the codebook would not list) is refused before it is stored.
    """
    try:
        return str(vocabulary(value))
    except ValueError:
        known = ", ".join(vocabulary)
        raise ValueError(f"{value!r} is not a {vocabulary.__name__} (one of: {known})") from None
