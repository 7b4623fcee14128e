"""The study service on a real database with the twin and a scripted participant.

Every test runs on a SQLite file and on a PostgreSQL schema of its own. Trials
run for real: the control service in rehearsal mode lets a scripted
participant drive the twin, with time running ``SPEED`` times faster than the
wall clock. A restart is a new store, control service and study service on
the same database, after either a graceful shutdown (the running trial is
closed as interrupted and the study hears of it) or a crash (nothing is
closed: the session and the trial rows still say running).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from backend.control.loop import RealTimeClock
from backend.control.service import ControlService, wait_until
from backend.robots.twin import TwinRobot
from backend.storage.db import make_engine
from backend.storage.store import DatabaseTrialStore
from backend.study.instruments import INSTRUMENTS
from backend.study.plan import MAX_SEED, draw_plan
from backend.study.runner import Record, SessionState
from backend.study.service import (
    CODE_MAX_LEN,
    ConflictError,
    InvalidError,
    NotFoundError,
    StudyService,
    screen_key,
)
from backend.study.store import StaleSessionError, StudyStore

SPEED = 8
#: Wall seconds to wait for a trial to end (a few at SPEED on a loaded machine).
TRIAL_TIMEOUT_S = 90.0
SEED = 20240611
REASON = "the participant let go of the joystick"


# --- the service, opened and closed like the running server ---------------------------


@dataclass
class Rig:
    """One process's worth of the service: store, control service, study service."""

    store: DatabaseTrialStore
    control: ControlService | None
    study: StudyService
    #: Sessions whose trial the start-up found cut (``StudyService.recover``).
    cut: list[int]
    closed: bool = False

    @property
    def arm(self) -> ControlService:
        assert self.control is not None
        return self.control

    def stop(self) -> None:
        """A graceful shutdown: a running trial is closed as interrupted, the study hears it."""
        if self.closed:
            return
        self.closed = True
        try:
            if self.control is not None:
                self.control.shutdown()
        finally:
            self.store.close()

    def crash(self) -> None:
        """The process dies: the loop stops, no trial is closed, nobody hears of anything."""
        control = self.arm
        control.loop.request_stop()
        assert wait_until(lambda: not control.running, 10.0)
        # Nothing was queued for the supervisor (no trial ended): let its thread go.
        control._finishing.put(None)
        assert control._supervisor is not None
        control._supervisor.join(10.0)
        control.robot.disconnect()
        self.closed = True
        self.store.close()


@pytest.fixture
def open_rig(db_url: str) -> Iterator[Callable[..., Rig]]:
    """Opens the service on the test's database, as ``backend.runtime`` does; closes it after."""
    rigs: list[Rig] = []

    def make(*, robot: bool = True) -> Rig:
        store = DatabaseTrialStore.open(db_url)
        try:
            control = (
                ControlService(
                    TwinRobot(control_rate_hz=500.0),
                    store,
                    # Sleep instead of spinning to each tick: on a small machine the
                    # writer and the test need the CPU the spin would take.
                    clock=RealTimeClock(speed=SPEED, spin_s=0.0),
                    rehearsal=True,
                )
                if robot
                else None
            )
            study = StudyService(StudyStore(store.engine), control)
            cut = study.recover()
            if control is not None:
                control.start()
        except BaseException:
            store.close()
            raise
        rig = Rig(store, control, study, cut)
        rigs.append(rig)
        return rig

    try:
        yield make
    finally:
        for rig in rigs:
            rig.stop()


# --- helpers ------------------------------------------------------------------------------


def enrol_and_start(study: StudyService, code: str = "P01", seed: int = SEED) -> int:
    participant = study.enrol(code, seed)
    return int(study.start_session(participant["id"])["id"])


def jump(study: StudyService, session_id: int, step_id: str) -> SessionState:
    """Fast-forward a session to the start of ``step_id`` (one stored transition)."""
    row = study.store.session(session_id)
    assert row is not None
    step = row.plan.step(step_id)
    state = SessionState(
        step_index=step.index, stage="awaiting_tablet" if step.kind == "survey" else "ready"
    )
    record = Record("step_action", {"action": "fast_forward", "step": step_id})
    study.store.save_transition(session_id, row.revision, state, [record])
    return state


def stage(study: StudyService, session_id: int) -> str:
    row = study.store.session(session_id)
    assert row is not None
    return row.state.stage


def wait_stage(study: StudyService, session_id: int, *stages: str) -> dict[str, Any]:
    """Wait until the session is in one of ``stages``; its view."""
    ok = wait_until(lambda: stage(study, session_id) in stages, TRIAL_TIMEOUT_S, poll_s=0.05)
    view = study.view(session_id)
    assert ok, f"session {session_id} stayed {view['stage']}, waiting for {stages}"
    return view


def run_to_review(rig: Rig, session_id: int) -> dict[str, Any]:
    """Start the current step's trial and let the scripted participant finish it."""
    view = rig.study.act(session_id, "start_trial")
    assert view["trial_id"] is not None
    assert view["stage"] in ("running", "review")
    view = wait_stage(rig.study, session_id, "review", "interrupted")
    assert view["stage"] == "review", "the trial was cut"
    return view


def start_and_wait_for_motion(rig: Rig, session_id: int) -> int:
    """Start the current step's trial and wait until it has run for a while (loop time)."""
    view = rig.study.act(session_id, "start_trial")
    assert view["stage"] == "running"
    trial_id = int(view["trial_id"])

    def moving() -> bool:
        trial = rig.arm.snapshot()["trial"]
        return trial is not None and trial["id"] == trial_id and trial["elapsed_s"] > 0.5

    assert wait_until(moving, 10.0)
    return trial_id


def events(study: StudyService, session_id: int, kind: str | None = None) -> list[dict[str, Any]]:
    """A session's events, oldest first (of one kind)."""
    out = list(reversed(study.store.events(session_id, limit=10_000)))
    return [e for e in out if kind is None or e["kind"] == kind]


def answers(instrument_id: str) -> dict[str, str]:
    """A full answer set: each item's first option."""
    return {item.id: item.options[0].value for item in INSTRUMENTS[instrument_id].items}


def submit_screen(study: StudyService, session_id: int, token: str) -> dict[str, Any]:
    """Answer the screen the tablet shows now; that screen."""
    screen = study.tablet_screen(session_id, token)
    assert screen["state"] == "question", screen
    s = screen["screen"]
    saved = study.submit_answers(
        session_id, token, s["key"], s["instrument"]["hash"], answers(s["instrument"]["id"])
    )
    assert saved == {"saved": True, "duplicate": False}
    return dict(s)


# --- enrolment and sessions -----------------------------------------------------------------


@pytest.mark.parametrize(
    "code",
    [
        "",
        "   ",
        "P 01",
        "P@01",
        "ann@example.org",
        "x" * (CODE_MAX_LEN + 1),
        "Jörg",
        "p;01",
        "p/01",
    ],
)
def test_enrolment_refuses_codes_that_are_not_pseudonyms(open_rig, code: str):
    study = open_rig(robot=False).study
    with pytest.raises(InvalidError, match="participant code"):
        study.enrol(code, 1)
    assert study.participants() == []


def test_enrolment_stores_the_plan_drawn_from_the_seed_and_refuses_duplicates(open_rig):
    study = open_rig(robot=False).study
    longest = "A-_9" * (CODE_MAX_LEN // 4)
    for code, seed in (("  P01 ", 0), (longest, MAX_SEED), ("p01", 7)):
        participant = study.enrol(code, seed, notes="pilot")
        assert participant["code"] == code.strip()
        assert participant["seed"] == seed
        assert study.plan(participant["id"]) == draw_plan(seed)
        stored = study.store.participant(participant["id"])
        assert stored is not None and stored["plan"] == draw_plan(seed).to_json_dict()
        assert participant["steps_total"] == len(draw_plan(seed).steps)
    with pytest.raises(ConflictError, match="enrolled already"):
        study.enrol("P01", 3)
    for bad_seed in (-1, MAX_SEED + 1, True, 1.5, "3"):
        with pytest.raises(InvalidError, match="seed"):
            study.enrol("P99", bad_seed)
    with pytest.raises(InvalidError, match="notes"):
        study.enrol("P98", 1, notes="n" * 2001)
    drawn = study.enrol("P97")  # no seed: one is drawn, and the plan is its plan
    assert 0 <= drawn["seed"] <= MAX_SEED
    assert study.plan(drawn["id"]) == draw_plan(drawn["seed"])
    assert sorted(p["code"] for p in study.participants()) == sorted(["P01", longest, "p01", "P97"])
    with pytest.raises(NotFoundError):
        study.plan(10_000)


def test_a_participant_has_one_active_session_at_a_time(open_rig):
    study = open_rig(robot=False).study
    first = study.enrol("P01", 1)
    other = study.enrol("P02", 2)
    view = study.start_session(first["id"])
    assert (view["status"], view["stage"], view["step_number"], view["revision"]) == (
        "active",
        "ready",
        1,
        0,
    )
    with pytest.raises(ConflictError, match="active session"):
        study.start_session(first["id"])
    second = study.start_session(other["id"])  # another participant: fine
    with pytest.raises(NotFoundError):
        study.start_session(10_000)
    # Once completed, the participant may start another session.
    row = study.store.session(view["id"])
    assert row is not None
    done = SessionState(step_index=len(row.plan.steps), stage="done")
    study.store.save_transition(row.id, row.revision, done, [])
    completed = study.view(view["id"])
    assert completed["status"] == "completed" and completed["ended_at"] is not None
    assert completed["actions"] == []
    with pytest.raises(ConflictError, match="completed"):
        study.act(view["id"], "continue")
    # Unblinding a completed session (to review its data) keeps when it was completed.
    after = study.act(view["id"], "unblind", reason="reviewing the perception data")
    assert after["unblinded"] is True and after["status"] == "completed"
    assert after["ended_at"] == completed["ended_at"]
    assert after["revision"] == completed["revision"] + 1
    again = study.start_session(first["id"])
    assert again["id"] not in (view["id"], second["id"])
    with pytest.raises(ConflictError):
        study.start_session(first["id"])


def test_a_stale_revision_is_refused_and_nothing_changes(open_rig):
    study = open_rig(robot=False).study
    sid = enrol_and_start(study)
    assert study.view(sid)["revision"] == 0
    view = study.act(sid, "continue", revision=0)
    assert (view["revision"], view["step"]["id"]) == (1, "demographics/survey")
    for stale in (0, 2):
        with pytest.raises(ConflictError, match="moved on"):
            study.act(sid, "pause", revision=stale)
    assert study.view(sid)["revision"] == 1 and not study.view(sid)["paused"]
    row = study.store.session(sid)
    assert row is not None
    with pytest.raises(StaleSessionError):  # the store refuses too, whoever asks
        study.store.save_transition(sid, 0, row.state, [])
    assert study.act(sid, "pause", revision=1)["revision"] == 2
    # An illegal action is refused with what to do instead, and nothing is stored.
    with pytest.raises(ConflictError, match="paused"):
        study.act(sid, "skip", reason=REASON, revision=2)
    with pytest.raises(InvalidError):  # a system report is not a request
        study.act(sid, "survey_completed")
    with pytest.raises(ConflictError, match="unknown action"):
        study.act(sid, "jump")
    assert study.view(sid)["revision"] == 2


# --- trials -----------------------------------------------------------------------------------


def check_trial_row(rig: Rig, trial_id: int, session_id: int, step_id: str, attempt: int):
    trial = rig.store.get_trial(trial_id)
    assert trial is not None
    row = rig.study.store.session(session_id)
    assert row is not None
    step = row.plan.step(step_id)
    assert {k: trial[k] for k in ("session_id", "phase", "step", "attempt")} == {
        "session_id": session_id,
        "phase": step.phase,
        "step": step.id,
        "attempt": attempt,
    }
    assert (trial["round"], trial["pair_position"], trial["delta"]) == (
        step.round,
        step.pair_position,
        step.delta,
    )
    assert (trial["task"], trial["goal"], trial["alpha_mode"]) == (
        step.task,
        step.goal,
        step.alpha_mode,
    )
    assert trial["alpha_initial"] == step.alpha
    assert trial["alpha_shown"] is step.show_alpha
    return trial


def test_trial_steps_run_on_the_twin_and_are_confirmed_corrected_stopped_and_rerun(open_rig):
    rig = open_rig()
    study = rig.study
    sid = enrol_and_start(study)
    plan = draw_plan(SEED)
    jump(study, sid, "perception/round-1/trial-1")

    # Agreement: the experimenter confirms what the twin reported.
    view = run_to_review(rig, sid)
    first = int(view["trial_id"])
    proposed = view["proposed_success"]
    trial = check_trial_row(rig, first, sid, "perception/round-1/trial-1", 1)
    assert trial["status"] == "ok" and proposed is not None
    assert trial["grasp_success"] is proposed and trial["samples_count"] > 0
    assert trial["success_confirmed"] is None
    with pytest.raises(ConflictError, match="needs success"):
        study.act(sid, "confirm")
    view = study.act(sid, "confirm", success=proposed)
    assert view["step"]["id"] == "perception/round-1/trial-2" and view["attempt"] == 1
    assert rig.store.get_trial(first)["success_confirmed"] is proposed
    assert events(study, sid, "deviation") == []

    # A correction: the opposite of the proposal is stored, and logged as a deviation.
    view = run_to_review(rig, sid)
    second = int(view["trial_id"])
    proposed = view["proposed_success"]
    assert proposed is not None
    view = study.act(sid, "confirm", success=not proposed)
    assert view["step"]["id"] == "perception/round-1/survey"
    assert view["stage"] == "awaiting_tablet"
    trial = check_trial_row(rig, second, sid, "perception/round-1/trial-2", 1)
    assert trial["success_confirmed"] is (not proposed)
    [correction] = events(study, sid, "deviation")
    assert correction["trial_id"] == second
    assert correction["detail"]["deviation"] == "correction"
    assert correction["detail"]["step"] == "perception/round-1/trial-2"
    assert correction["detail"]["proposed_success"] is proposed
    assert correction["detail"]["success"] is (not proposed)

    # Stopped while running: interrupted, re-run only with a reason, as attempt 2.
    study.act(sid, "skip", reason="the tablet is charging")
    assert study.view(sid)["step"]["id"] == "perception/round-2/trial-1"
    stopped = start_and_wait_for_motion(rig, sid)
    view = study.view(sid)
    assert view["actions"] == ["stop_trial", "unblind"]
    study.act(sid, "stop_trial")
    view = wait_stage(study, sid, "interrupted")
    assert (view["trial_id"], view["attempt"], view["proposed_success"]) == (stopped, 1, None)
    assert view["actions"] == ["rerun", "skip", "pause", "unblind"]
    assert rig.store.get_trial(stopped)["status"] == "aborted"
    with pytest.raises(ConflictError, match="no trial of this session is running"):
        study.act(sid, "stop_trial")
    with pytest.raises(ConflictError):
        study.act(sid, "confirm", success=True)
    for blank in (None, "", "  "):
        with pytest.raises(ConflictError, match="needs a reason"):
            study.act(sid, "rerun", reason=blank)
    view = study.act(sid, "rerun", reason=REASON, revision=view["revision"])
    assert (view["stage"], view["attempt"], view["trial_id"]) == ("ready", 2, None)
    rerun = events(study, sid, "deviation")[-1]
    assert rerun["detail"]["deviation"] == "rerun" and rerun["detail"]["reason"] == REASON
    again = start_and_wait_for_motion(rig, sid)
    assert again != stopped
    check_trial_row(rig, stopped, sid, "perception/round-2/trial-1", 1)
    check_trial_row(rig, again, sid, "perception/round-2/trial-1", 2)
    study.act(sid, "stop_trial")
    wait_stage(study, sid, "interrupted")
    trials = study.view(sid)["trials"]
    assert [(t["id"], t["step"], t["attempt"]) for t in trials] == [
        (first, "perception/round-1/trial-1", 1),
        (second, "perception/round-1/trial-2", 1),
        (stopped, "perception/round-2/trial-1", 1),
        (again, "perception/round-2/trial-1", 2),
    ]
    assert plan.step("perception/round-2/trial-1").round == 2


def test_perception_trials_are_blind_until_unblinded_with_a_reason(open_rig):
    rig = open_rig()
    study = rig.study
    sid = enrol_and_start(study)
    plan = draw_plan(SEED)
    step = plan.step("perception/round-3/trial-1")
    jump(study, sid, step.id)
    view = study.view(sid)
    assert view["step"]["alpha"] is None and view["step"]["delta"] is None
    assert view["step"]["blinded"] is True

    trial_id = start_and_wait_for_motion(rig, sid)
    live = rig.arm.snapshot()
    assert live["alpha"] is None and live["alpha_blinded"] is True
    # Nothing alpha could be read from: the commands' blend and their angle.
    for key in ("a_user", "a_robot", "a_out", "theta_d_rad"):
        assert live[key] is None, key
    assert live["trial"]["theta_d_mean_rad"] is None
    assert live["p_tcp"] is not None  # the rest stays live
    view = study.view(sid)
    assert view["step"]["alpha"] is None and view["step"]["delta"] is None

    def listed() -> dict[str, Any]:
        trials = study.mask_trials(rig.store.list_trials())
        return next(t for t in trials if t["id"] == trial_id)

    hidden = listed()
    assert hidden["blinded"] is True
    assert all(
        hidden[k] is None for k in ("alpha_initial", "alpha_mean", "delta", "theta_d_mean_rad")
    )

    for blank in (None, "", "   "):
        with pytest.raises(ConflictError, match="needs a reason"):
            study.act(sid, "unblind", reason=blank)
    view = study.act(sid, "unblind", reason="the arm behaves oddly; check the alpha")
    assert view["unblinded"] is True
    assert view["step"]["alpha"] == step.alpha and view["step"]["delta"] == step.delta
    assert "blinded" not in view["step"]
    live = rig.arm.snapshot()
    assert live["alpha"] == pytest.approx(step.alpha) and live["alpha_blinded"] is False
    assert live["a_out"] is not None
    shown = listed()
    assert "blinded" not in shown
    assert shown["alpha_initial"] == step.alpha and shown["delta"] == step.delta
    [unblind] = [e for e in events(study, sid) if e["detail"].get("action") == "unblind"]
    assert unblind["detail"]["reason"] == "the arm behaves oddly; check the alpha"

    # Blind again after the trial: the live alpha (still the trial's) is hidden again.
    wait_stage(study, sid, "review", "interrupted")
    view = study.act(sid, "blind")
    assert view["step"]["alpha"] is None
    assert rig.arm.snapshot()["alpha"] is None
    assert listed()["alpha_initial"] is None
    # Unblinding between trials shows the live alpha too.
    study.act(sid, "unblind", reason="reviewing the trial")
    assert rig.arm.snapshot()["alpha"] == pytest.approx(step.alpha)


# --- restarts -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Cut:
    """A restart case: where the session stands, and how the process stops."""

    step_id: str
    how: str  # graceful | crash | lost_report
    expect_stage: str = "interrupted"


RESTARTS = {
    "teleop_training": Cut("teleop_training/holder", "graceful"),
    "assist_training": Cut("assist_training/cylinder-far", "crash"),
    "perception": Cut("perception/round-2/trial-2", "crash"),
    "final_training": Cut("final_training/3", "lost_report", "review"),
    "preference": Cut("preference/5", "graceful"),
}


def read_back(db_url: str, session_id: int, trial_id: int | None) -> tuple[Any, str | None]:
    """The session row and the trial's status as a stopped process left them."""
    engine = make_engine(db_url)
    try:
        store = StudyStore(engine)
        row = store.session(session_id)
        return row, None if trial_id is None else store.trial_status(trial_id)
    finally:
        engine.dispose()


def finish_step(rig: Rig, session_id: int, step_index: int) -> dict[str, Any]:
    """Confirm the step's trial as the twin proposed, and move on to the next step."""
    view = rig.study.view(session_id)
    assert view["stage"] == "review"
    view = rig.study.act(session_id, "confirm", success=bool(view["proposed_success"]))
    if view["stage"] == "confirmed":
        view = rig.study.act(session_id, "continue")
    assert view["step_number"] == step_index + 2
    return view


@pytest.mark.slow
@pytest.mark.parametrize("phase", list(RESTARTS))
def test_a_restart_in_the_middle_of_a_trial_phase_resumes_at_the_same_step(
    open_rig, db_url: str, phase: str
):
    case = RESTARTS[phase]
    rig = open_rig()
    sid = enrol_and_start(rig.study, seed=SEED)
    plan = draw_plan(SEED)
    step = plan.step(case.step_id)
    assert step.phase == phase and step.kind == "trial"
    assert plan.steps[step.index - 1].phase == phase  # in the middle of the phase
    jump(rig.study, sid, step.id)

    if case.how == "lost_report":
        # The trial ends on the arm, but the study never hears of it (as when the process
        # dies between closing the trial's row and reporting its end).
        view = rig.study.act(sid, "start_trial")
        trial_id = int(view["trial_id"])
        rig.arm._trial_end_listeners = []
        assert wait_until(
            lambda: rig.store.get_trial(trial_id)["status"] != "running",
            TRIAL_TIMEOUT_S,
            poll_s=0.05,
        )
    else:
        trial_id = start_and_wait_for_motion(rig, sid)
    before = rig.study.store.session(sid)
    assert before is not None and before.state.stage == "running"
    assert before.state.trial_id == trial_id
    old_events = events(rig.study, sid)
    if case.how == "crash":
        rig.crash()
    else:
        rig.stop()

    # What the stopped process left in the database.
    left, trial_status = read_back(db_url, sid, trial_id)
    if case.how == "graceful":  # the trial was closed and the study moved on
        assert (left.state.stage, left.revision, trial_status) == (
            "interrupted",
            before.revision + 1,
            "interrupted",
        )
    elif case.how == "crash":  # nothing was closed
        assert (left.state, left.revision, trial_status) == (
            before.state,
            before.revision,
            "running",
        )
    else:  # the trial was closed, the study never heard
        assert (left.state, left.revision, trial_status) == (before.state, before.revision, "ok")

    # The restart.
    rig = open_rig()
    assert rig.cut == ([] if case.how == "graceful" else [sid])
    row = rig.study.store.session(sid)
    assert row is not None and row.status == "active"
    assert row.plan == before.plan == plan
    assert (row.state.step_index, row.state.attempt, row.state.trial_id) == (
        step.index,
        1,
        trial_id,
    )
    assert row.state.stage == case.expect_stage
    assert row.revision == left.revision + (0 if case.how == "graceful" else 1)
    trial = rig.store.get_trial(trial_id)
    assert trial is not None
    assert trial["status"] == ("ok" if case.how == "lost_report" else "interrupted")
    history = events(rig.study, sid)
    assert history[: len(old_events)] == old_events  # the history continues
    [ended] = [e for e in history[len(old_events) :] if e["detail"].get("action") == "trial_ended"]
    assert ended["detail"]["step"] == step.id and ended["trial_id"] == trial_id
    if case.how != "graceful":
        assert ended["detail"]["reason"] == "recovered after a restart"
    view = rig.study.view(sid)
    assert view["step"]["id"] == step.id and view["revision"] == row.revision

    # The session goes on.
    if case.how == "lost_report":
        # The robot's verdict survives: what it proposed is what the trial row says.
        assert trial["grasp_success"] is not None
        assert view["proposed_success"] is trial["grasp_success"]
        finish_step(rig, sid, step.index)
        assert rig.store.get_trial(trial_id)["success_confirmed"] is trial["grasp_success"]
        return
    with pytest.raises(ConflictError, match="needs a reason"):
        rig.study.act(sid, "rerun")
    view = rig.study.act(sid, "rerun", reason="the server was restarted", revision=row.revision)
    assert (view["stage"], view["attempt"]) == ("ready", 2)
    view = run_to_review(rig, sid)
    rerun_id = int(view["trial_id"])
    check_trial_row(rig, trial_id, sid, step.id, 1)
    assert check_trial_row(rig, rerun_id, sid, step.id, 2)["status"] == "ok"
    finish_step(rig, sid, step.index)

    if phase == "perception":
        # The round's survey: one screen answered, then a restart, then the other.
        survey = plan.steps[step.index + 1]
        assert survey.kind == "survey" and survey.about_step == step.id
        pairing = rig.study.pair_tablet(sid, "http://panel.test")
        first = submit_screen(rig.study, sid, pairing.token)
        assert (first["number"], first["total"]) == (1, 2)
        rig.stop()
        rig = open_rig()
        assert rig.cut == []
        view = rig.study.view(sid)
        assert (view["stage"], view["step"]["id"]) == ("awaiting_tablet", survey.id)
        assert view["tablet"]["screen"] == {"answered": 1, "total": 2, "waiting_for": "soa"}
        second = submit_screen(rig.study, sid, pairing.token)
        assert second["key"] == screen_key(survey.id, "soa") and second["number"] == 2
        view = rig.study.view(sid)
        assert view["step"]["id"] == plan.steps[survey.index + 1].id
        stored = rig.study.store.answers(sid, survey.id)
        assert {a["instrument"] for a in stored} == {"perception", "soa"}
        assert {a["trial_id"] for a in stored} == {rerun_id}  # about the accepted re-run


@pytest.mark.parametrize("how", ["graceful", "crash"])
def test_a_restart_during_the_demographics_questionnaire_keeps_the_tablet_screen(
    open_rig, db_url: str, how: str
):
    rig = open_rig()
    sid = enrol_and_start(rig.study)
    rig.study.act(sid, "continue")
    pairing = rig.study.pair_tablet(sid, "http://panel.test")
    screen = rig.study.tablet_screen(sid, pairing.token)
    assert screen["state"] == "question"
    assert screen["screen"]["key"] == screen_key("demographics/survey", "demographics")
    before = rig.study.store.session(sid)
    assert before is not None and before.state.stage == "awaiting_tablet"
    if how == "crash":
        rig.crash()
    else:
        rig.stop()
    left, _ = read_back(db_url, sid, None)
    assert (left.state, left.revision) == (before.state, before.revision)

    rig = open_rig()
    assert rig.cut == []
    row = rig.study.store.session(sid)
    assert row is not None
    assert (row.state, row.revision, row.plan) == (before.state, before.revision, before.plan)
    # The paired tablet still works and shows the same screen.
    assert rig.study.tablet_screen(sid, pairing.token) == screen
    submit_screen(rig.study, sid, pairing.token)
    view = rig.study.view(sid)
    assert (view["step"]["id"], view["stage"], view["revision"]) == (
        "teleop_training/intro",
        "ready",
        before.revision + 1,
    )
    assert {a["item"] for a in rig.study.store.answers(sid)} == set(answers("demographics"))
    view = rig.study.act(sid, "continue")
    assert view["step"]["id"] == "teleop_training/pringles"
    assert view["actions"][0] == "start_trial"


def test_a_trial_whose_row_cannot_be_closed_leaves_the_session_interrupted_not_stuck(
    open_rig, monkeypatch
):
    """The database refuses to close the trial: the session must still be able to go on."""
    rig = open_rig()
    study = rig.study
    sid = enrol_and_start(study)
    jump(study, sid, "perception/round-1/trial-1")
    trial_id = start_and_wait_for_motion(rig, sid)

    def refuse(*args: object, **kwargs: object) -> None:
        raise RuntimeError("the database is gone (injected)")

    monkeypatch.setattr(rig.store, "finish_trial", refuse)
    study.act(sid, "stop_trial")
    view = wait_stage(study, sid, "interrupted")
    assert view["trial_id"] == trial_id
    assert rig.store.get_trial(trial_id)["status"] == "running"  # fixed at the next start
    monkeypatch.undo()
    view = study.act(sid, "rerun", reason=REASON)
    assert (view["stage"], view["attempt"]) == ("ready", 2)
