"""The running study: enrolment, sessions guided through their plans, the tablet.

``StudyService`` joins the pure runner (``backend.study.runner``) to the
database (``StudyStore``) and the arm (``ControlService``). Every transition
is checked by the runner, then stored in one transaction before the caller
hears of it; the control service's trial-end reports move a session from
``running`` to ``review`` or ``interrupted``. A restart resumes each session
at the step it had reached: a trial that a crash or a shutdown cut is found
``interrupted`` and waits for a re-run.

Blinding: a perception-test step shows the experimenter neutral labels (its
round and position, never its alpha or delta) and hides the live alpha,
unless the session is unblinded on purpose (a logged action with a reason).

The dial: a session at a trial step that waits for its start (``ready``, not
paused) has that trial *armed* on the robot (``ControlService.arm``), so the
dial is live, shown and recorded before the start. When its dial is an
absolute knob away from the initial alpha, *start* is refused with what to do
(``dial_start_problem`` in the view); the experimenter may start anyway with
``override_dial`` and a reason, a logged deviation (``dial_not_at_start``).

The record before a survey: the tablet shows the questions about a trial (a
perception round's comparison and sense-of-agency items) only when the record
of every trial they rate is whole (``backend.storage.record_check``). If one is
not, the panel's view says what is wrong (``record_check``) and offers *re-run*
(with a reason, a logged deviation): the session goes back to the first such
trial's step, at its next attempt; the tablet waits meanwhile.

The tablet holds a token scoped to one session (only its SHA-256 is stored;
pairing again replaces it). It sees the current question set of its session
and nothing else.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from sqlalchemy import Connection
from sqlalchemy.exc import IntegrityError

from backend.control.assistance import Assistance
from backend.control.process import ControlProcess
from backend.control.service import ControlService, DialNotAtStartError, ServiceError, TrialSpec
from backend.storage.record_check import RecordCheck, check_record
from backend.study import runner
from backend.study.instruments import INSTRUMENTS, AnswerError, score, validate_answers
from backend.study.plan import (
    MAX_SEED,
    PHASES,
    Plan,
    PlanError,
    PlanOptions,
    Step,
    draw_plan,
    load_plan,
)
from backend.study.runner import Action, SessionState, TransitionError
from backend.study.store import (
    Answer,
    CodeTakenError,
    SessionRow,
    StaleSessionError,
    StudyStore,
    answers_by_instrument,
)
from backend.vocabulary import EventKind

log = logging.getLogger(__name__)

#: Pseudonymous participant codes: letters, digits, '-' and '_' (no names, no e-mail).
CODE_CHARS: Final = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")
CODE_MAX_LEN: Final = 32
NOTES_MAX_LEN: Final = 2000
REASON_MAX_LEN: Final = 500
#: What the panel's trial list hides of a perception-test trial while blind.
BLINDED_TRIAL_FIELDS: Final = (
    "alpha_initial",
    "alpha_mean",
    "alpha_std",
    "alpha_changes",
    "delta",
    "theta_d_mean_rad",  # the mean angle between a_out and a_user grows with alpha
)


class StudyError(Exception):
    """Base of the study's refusals; ``status`` is the HTTP status that fits."""

    status = 400


class NotFoundError(StudyError):
    """No such participant or session."""

    status = 404


class ConflictError(StudyError):
    """Not possible in the current state (an illegal transition, a stale request ...)."""

    status = 409


class InvalidError(StudyError):
    """Malformed input (a bad code, seed, answer ...)."""

    status = 422


class TabletUnauthorizedError(StudyError):
    """No token, or a token of no session."""

    status = 401


class TabletForbiddenError(StudyError):
    """A token of another session."""

    status = 403


@dataclass(frozen=True)
class Pairing:
    """A new tablet token (shown once) and the address the QR code carries."""

    session_id: int
    token: str
    url: str


def token_sha256(token: str) -> str:
    """What is stored of a tablet token."""
    return hashlib.sha256(token.encode()).hexdigest()


def is_blind(step: Step | None, state: SessionState) -> bool:
    """Does the experimenter see neutral labels for this step (perception test, not unblinded)?"""
    return step is not None and step.phase == "perception" and not state.unblinded


def public_step(step: Step, state: SessionState) -> dict[str, Any]:
    """The step as the panel may show it (no alpha or delta while blind)."""
    out = step.model_dump(mode="json")
    if is_blind(step, state):
        out["alpha"] = None
        out["delta"] = None
        out["blinded"] = True
    return out


def screen_key(step_id: str, instrument: str) -> str:
    """The id of one tablet screen: a survey step's instrument."""
    return f"{step_id}#{instrument}"


def rated_steps(plan: Plan, step: Step) -> list[Step]:
    """The trial steps a survey step's questions are about, in plan order.

    A perception round's survey compares the round's two trials and asks the
    sense-of-agency items about the second; another survey rates its
    ``about_step``; a survey about no trial (demographics) rates none.
    """
    if step.kind != "survey" or step.about_step is None:
        return []
    if step.round is not None:
        return [
            s
            for s in plan.steps
            if s.kind == "trial" and s.phase == step.phase and s.round == step.round
        ]
    return [plan.step(step.about_step)]


class StudyService:
    """Participants, sessions and the tablet; see the module docstring."""

    def __init__(self, store: StudyStore, control: ControlService | ControlProcess | None) -> None:
        self.store = store
        self.control = control
        self._lock = threading.RLock()
        #: Monotonic time the tablet of each session last asked for its screen.
        self._tablet_seen: dict[int, float] = {}
        #: The newest trial started here (session, trial, step): the live state shows its alpha
        #: until the next trial, so the blinding switch applies to it while it runs and after.
        self._newest_trial: tuple[int, int, Step] | None = None
        if control is not None:
            control.add_trial_end_listener(self._on_trial_end)

    # -- start-up ---------------------------------------------------------------------------

    def recover(self) -> list[int]:
        """Resume every active session after a restart; ids of sessions whose trial was cut."""
        cut = []
        with self._lock:
            for row in self.store.sessions("active"):
                status, grasp_success = (
                    self.store.trial_outcome(row.state.trial_id)
                    if row.state.trial_id is not None
                    else (None, None)
                )
                t = runner.recover(row.plan, row.state, status, grasp_success)
                if t is None:
                    continue
                self.store.save_transition(row.id, row.revision, t.state, t.records)
                cut.append(row.id)
                log.warning(
                    "session %d: trial %s was cut (%s); the step waits for a re-run",
                    row.id,
                    row.state.trial_id,
                    status,
                )
        return cut

    # -- participants -----------------------------------------------------------------------

    def enrol(
        self,
        code: str,
        seed: int | None = None,
        notes: str = "",
        options: PlanOptions | None = None,
    ) -> dict[str, Any]:
        """Enrol a participant under a pseudonymous ``code``; the plan is drawn and stored now.

        ``options``: the protocol's choices beyond the paper (the agency cap, goal inference).
        """
        code = code.strip()
        if not code or len(code) > CODE_MAX_LEN or not set(code) <= CODE_CHARS:
            raise InvalidError(
                f"a participant code is 1-{CODE_MAX_LEN} letters, digits, '-' or '_' "
                "(a pseudonym: never a name or contact detail)"
            )
        if len(notes) > NOTES_MAX_LEN:
            raise InvalidError(f"notes are at most {NOTES_MAX_LEN} characters")
        if seed is None:
            seed = secrets.randbelow(MAX_SEED + 1)
        try:
            plan = draw_plan(seed, options)
        except PlanError as exc:
            raise InvalidError(str(exc)) from exc
        try:
            row = self.store.add_participant(code, plan, notes)
        except CodeTakenError as exc:
            raise ConflictError(str(exc)) from exc
        log.info("participant %s enrolled (seed %d, plan v%d)", code, seed, plan.plan_version)
        return self._participant_out(row)

    def participants(self) -> list[dict[str, Any]]:
        """Every participant with their sessions."""
        return self.store.participants()

    def participant(self, participant_id: int) -> dict[str, Any]:
        """One participant with the plan's summary (blind: no alpha values)."""
        row = self.store.participant(participant_id)
        if row is None:
            raise NotFoundError(f"no participant {participant_id}")
        return self._participant_out(row)

    def plan(self, participant_id: int) -> Plan:
        """A participant's stored plan, alphas included (refused while their session is blind)."""
        row = self.store.participant(participant_id)
        if row is None:
            raise NotFoundError(f"no participant {participant_id}")
        self.refuse_while_blind("the plan", participant_id)
        return load_plan(row["plan"])

    @staticmethod
    def _participant_out(row: Mapping[str, Any]) -> dict[str, Any]:
        plan = row["plan"]
        return {
            "id": row["id"],
            "code": row["code"],
            "seed": row["seed"],
            "plan_generator": row["plan_generator"],
            "plan_version": row["plan_version"],
            "notes": row["notes"],
            "created_at": row["created_at"],
            "steps_total": len(plan["steps"]),
            # The protocol's choices beyond the paper (absent in plans stored before them).
            "options": plan.get("options") or {},
        }

    # -- sessions ---------------------------------------------------------------------------

    def start_session(self, participant_id: int) -> dict[str, Any]:
        """Open a session for a participant (one active session per participant)."""
        with self._lock:
            participant = self.store.participant(participant_id)
            if participant is None:
                raise NotFoundError(f"no participant {participant_id}")
            for s in self.store.sessions("active"):
                if s.participant_id == participant_id:
                    raise ConflictError(
                        f"participant {participant['code']} has an active session "
                        f"({s.id}); resume it instead"
                    )
            plan = load_plan(participant["plan"])
            state = runner.initial_state(plan)
            record = runner.Record(
                EventKind.SESSION_START,
                {"participant": participant["code"], "plan_version": plan.plan_version},
            )
            sid = self.store.add_session(participant_id, state, [record])
            self._sync_arm(sid)
        log.info("session %d started for participant %s", sid, participant["code"])
        return self.view(sid)

    def sessions(self) -> list[dict[str, Any]]:
        """Every session, in short."""
        return [
            {
                "id": r.id,
                "participant_id": r.participant_id,
                "participant_code": r.participant_code,
                "status": r.status,
                "step_number": min(r.state.step_index + 1, len(r.plan.steps)),
                "steps_total": len(r.plan.steps),
                "stage": r.state.stage,
                "paused": r.state.paused,
                "alpha_blind": is_blind(runner.current_step(r.plan, r.state), r.state),
                "started_at": r.started_at,
            }
            for r in self.store.sessions()
        ]

    def _row(self, session_id: int) -> SessionRow:
        row = self.store.session(session_id)
        if row is None:
            raise NotFoundError(f"no session {session_id}")
        return row

    def view(self, session_id: int) -> dict[str, Any]:
        """What the panel shows of a session: the step, what to do now, the tablet, the log."""
        row = self._row(session_id)
        plan, state = row.plan, row.state
        step = runner.current_step(plan, state)
        actions = runner.allowed_actions(plan, state)
        if not (state.unblinded or (step is not None and step.phase == "perception")):
            actions = [a for a in actions if a != "unblind"]  # only where α is blind
        if state.stage == "running" and not state.paused:
            actions.insert(0, "stop_trial")
        record = self._record_check(row)
        blocked = record is not None and not record["whole"]
        if blocked and not state.paused:
            actions.insert(0, "rerun")
        skipped = {
            e["detail"].get("step")
            for e in self.store.events(session_id, limit=10_000, kind=EventKind.DEVIATION)
            if e["detail"].get("deviation") == "skip"
        }
        outline = [
            {
                "index": s.index,
                "id": s.id,
                "phase": s.phase,
                "kind": s.kind,
                "title": s.title,
                "state": (
                    "skipped"
                    if s.id in skipped and s.index < state.step_index
                    else "done"
                    if s.index < state.step_index
                    else "current"
                    if s.index == state.step_index
                    else "pending"
                ),
            }
            for s in plan.steps
        ]
        return {
            "id": row.id,
            "participant_id": row.participant_id,
            "participant_code": row.participant_code,
            "status": row.status,
            "revision": row.revision,
            "plan_version": plan.plan_version,
            "stage": state.stage,
            "paused": state.paused,
            "unblinded": state.unblinded,
            "attempt": state.attempt,
            "trial_id": state.trial_id,
            "proposed_success": state.proposed_success,
            "step_number": min(state.step_index + 1, len(plan.steps)),
            "steps_total": len(plan.steps),
            "phase": step.phase if step else None,
            "phase_title": PHASES[step.phase] if step else None,
            "step": public_step(step, state) if step else None,
            "guidance": _guidance(step, state, blocked=blocked),
            "record_check": record,
            "agency": self.agency_points(row),
            "dial_start_problem": self._dial_start_problem(step, state),
            "actions": actions,
            "tablet": self._tablet_progress(row),
            "outline": outline,
            "trials": self.store.session_trials(session_id),
            "events": self.store.events(session_id, limit=30),
            "started_at": row.started_at,
            "ended_at": row.ended_at,
        }

    def act(
        self,
        session_id: int,
        name: str,
        *,
        reason: str | None = None,
        success: bool | None = None,
        revision: int | None = None,
        override_dial: bool = False,
    ) -> dict[str, Any]:
        """Apply the experimenter's action ``name``; the new view, or a refusal that says why.

        ``override_dial`` (``start_trial`` only, with a reason): start although the
        absolute dial is not at the initial alpha, a logged deviation.
        """
        self.apply(
            session_id,
            name,
            reason=reason,
            success=success,
            revision=revision,
            override_dial=override_dial,
        )
        return self.view(session_id)

    def apply(
        self,
        session_id: int,
        name: str,
        *,
        reason: str | None = None,
        success: bool | None = None,
        revision: int | None = None,
        override_dial: bool = False,
    ) -> None:
        """``act`` without building the panel's view after it (a simulated session's driver).

        The same checks, refusals and records as ``act``.
        """
        if reason is not None and len(reason) > REASON_MAX_LEN:
            raise InvalidError(f"a reason is at most {REASON_MAX_LEN} characters")
        if name in runner.SYSTEM_ACTIONS:
            raise InvalidError(f"{name!r} is reported by the system, not requested")
        with self._lock:
            row = self._row(session_id)
            if revision is not None and revision != row.revision:
                raise ConflictError(
                    f"session {session_id} moved on (revision {row.revision}, the request "
                    f"saw {revision}); reload and try again"
                )
            if name == "stop_trial":
                self._stop_trial(row)
            elif name == "start_trial":
                self._start_trial(row, override_dial=override_dial, reason=reason)
            elif name == "rerun" and row.state.stage == "awaiting_tablet":
                self._rerun_from_survey(row, reason)
            else:
                self._transition(row, Action(name, reason=reason, success=success))
            self._sync_arm(session_id)

    def agency_points(self, row: SessionRow) -> dict[str, Any]:
        """Each rated trial's agency proxy (its mean theta_d) against its SoA answers so far.

        RQ4 live: one point per trial the participant rated on the ``soa`` items
        (the mean of the four scored items, 1-5). Blinding as in ``mask_trials``:
        the proxy of a perception-test trial grows with alpha, so its points are
        only counted (``hidden``) while the session is not unblinded.
        """
        soa: dict[int, list[float]] = {}
        for a in self.store.answers(row.id):
            if a["instrument"] == "soa" and a["trial_id"] is not None and a["score"] is not None:
                soa.setdefault(int(a["trial_id"]), []).append(float(a["score"]))
        points, hidden = [], 0
        proxies = self.store.trial_proxies(list(soa))
        for trial_id, scores in soa.items():
            phase, proxy = proxies.get(trial_id, (None, None))
            if phase == "perception" and not row.state.unblinded:
                hidden += 1
                continue
            points.append(
                {
                    "trial_id": trial_id,
                    "theta_d_mean_rad": proxy,
                    "soa_mean": sum(scores) / len(scores),
                }
            )
        return {"points": points, "hidden": hidden}

    def check_records(self, row: SessionRow) -> list[tuple[Step, RecordCheck]]:
        """The record check of each trial the session's open survey rates (its accepted run).

        Empty unless the session awaits the tablet at a survey about trials; a rated
        step without an accepted trial (skipped) has nothing to check.
        """
        step = runner.current_step(row.plan, row.state)
        if step is None or row.state.stage != "awaiting_tablet":
            return []
        out = []
        for rated in rated_steps(row.plan, step):
            trial_id = self.store.accepted_trial(row.id, rated.id)
            if trial_id is None:
                continue
            check = check_record(self.store.engine, trial_id)  # one query: checked each time
            if not check.whole:
                log.warning(
                    "session %d: the record of trial %d (%s) is not whole: %s",
                    row.id,
                    trial_id,
                    rated.id,
                    "; ".join(check.problems),
                )
            out.append((rated, check))
        return out

    def _record_check(self, row: SessionRow) -> dict[str, Any] | None:
        """What the panel shows of the open survey's record check (None: no survey about trials)."""
        checks = self.check_records(row)
        if not checks:
            return None
        broken = [(step, check) for step, check in checks if not check.whole]
        return {
            "whole": not broken,
            "trials": [{"step": step.id, **check.to_json()} for step, check in checks],
            "rerun_step": broken[0][0].id if broken else None,
            "problem": "; ".join(
                f"trial {check.trial_id} ({step.title}): {', '.join(check.problems)}"
                for step, check in broken
            )
            or None,
        }

    def _survey_blocked(self, row: SessionRow) -> str | None:
        """Why the open survey may not be answered yet (a rated record is not whole), or None."""
        record = self._record_check(row)
        return None if record is None or record["whole"] else record["problem"]

    def _rerun_from_survey(self, row: SessionRow, reason: str | None) -> None:
        """Back to the first rated trial whose record is not whole, at its next attempt."""
        record = self._record_check(row)
        if record is None or record["whole"]:
            raise ConflictError(
                "the records of the trials this survey rates are whole: nothing to re-run; "
                "wait for the participant's answers on the tablet"
            )
        step = row.plan.step(record["rerun_step"])
        attempts = [
            t["attempt"] or 0 for t in self.store.session_trials(row.id) if t["step"] == step.id
        ]
        action = Action("rerun", reason=reason, back_to=(step.index, max(attempts, default=0) + 1))
        broken = runner.Record(
            EventKind.DEVIATION,
            {
                "action": "rerun",
                "step": step.id,
                "deviation": "record_not_whole",
                "problem": record["problem"],
                "reason": reason,
            },
        )
        self._transition(row, action, [broken])

    def _spec(self, step: Step, state: SessionState) -> TrialSpec:
        """The control service's request for trial step ``step``."""
        assert step.task and step.goal and step.alpha_mode and step.alpha is not None
        return TrialSpec(
            step.task,
            step.goal,
            step.alpha_mode,
            step.alpha,
            show_alpha=step.show_alpha,
            blind=is_blind(step, state),
            assistance=Assistance(
                alpha_cap=step.alpha_cap,
                theta_max_rad=step.theta_max_rad,
                goal_source=step.goal_source,
                goal_candidates=step.goal_candidates,
            ),
        )

    def _waits_for_start(self, step: Step | None, state: SessionState) -> bool:
        return (
            step is not None
            and step.kind == "trial"
            and state.stage == "ready"
            and not state.paused
        )

    def _dial_start_problem(self, step: Step | None, state: SessionState) -> str | None:
        if self.control is None or step is None or not self._waits_for_start(step, state):
            return None
        return self.control.dial_start_problem(self._spec(step, state))

    def _sync_arm(self, session_id: int) -> None:
        """Arm the session's trial when it waits for its start; disarm it otherwise."""
        if self.control is None:
            return
        row = self.store.session(session_id)
        if row is None:
            return
        step = runner.current_step(row.plan, row.state)
        try:
            if step is not None and self._waits_for_start(step, row.state):
                self.control.arm(self._spec(step, row.state), owner=row.id)
            else:
                self.control.disarm(owner=row.id)
        except ServiceError as exc:  # e.g. another trial runs: start_trial arms it later
            log.info("session %d: its trial is not armed: %s", session_id, exc)

    def _save(
        self,
        row: SessionRow,
        state: SessionState,
        records: Sequence[runner.Record],
        **extra: Any,
    ) -> int:
        """Store a transition of ``row``; a session changed meanwhile is a 409, never a 500."""
        try:
            return self.store.save_transition(row.id, row.revision, state, records, **extra)
        except (StaleSessionError, IntegrityError) as exc:
            # IntegrityError: another server on the same database stored these answers first.
            raise ConflictError(
                f"session {row.id} changed meanwhile; reload and try again"
            ) from exc

    def _transition(
        self, row: SessionRow, action: Action, extra: Sequence[runner.Record] = ()
    ) -> int:
        try:
            t = runner.apply(row.plan, row.state, action)
        except TransitionError as exc:
            raise ConflictError(str(exc)) from exc
        records = (*t.records, *extra)
        rev = self._save(row, t.state, records, confirm_trial=t.confirm_trial)
        if action.name in ("unblind", "blind") and self.control is not None:
            newest = self._newest_trial
            if (
                newest is not None
                and newest[0] == row.id
                and self.control.current_trial_id in (None, newest[1])
            ):
                self.control.set_blind(is_blind(newest[2], t.state))
        return rev

    def _start_trial(
        self, row: SessionRow, *, override_dial: bool = False, reason: str | None = None
    ) -> None:
        plan, state = row.plan, row.state
        try:
            runner.apply(plan, state, Action("start_trial"))
        except TransitionError as exc:
            raise ConflictError(str(exc)) from exc
        if self.control is None:
            raise ConflictError("no robot is connected")
        if override_dial and not (reason and reason.strip()):
            raise ConflictError(
                "starting with the dial away from its start needs a reason "
                "(it is logged as a deviation)"
            )
        step = runner.current_step(plan, state)
        assert step is not None
        spec = self._spec(step, state)
        dial_problem = self.control.dial_start_problem(spec)
        study = {
            "session_id": row.id,
            "phase": step.phase,
            "step": step.id,
            "round": step.round,
            "pair_position": step.pair_position,
            "delta": step.delta,
            "alpha_shown": step.show_alpha,
            "data_collection": step.data_collection,
            "attempt": state.attempt,
        }
        dial_reading = self.control.hub.dial_status().reading if dial_problem else None

        def record_start(conn: Connection, trial_id: int) -> None:
            """The session's ``trial_started``, in the trial row's own transaction."""
            t = runner.apply(plan, state, Action("trial_started", trial_id=trial_id))
            extra = []
            if dial_problem is not None:
                extra.append(
                    runner.Record(
                        "deviation",
                        {
                            "action": "start_trial",
                            "step": step.id,
                            "attempt": state.attempt,
                            "trial_id": trial_id,
                            "deviation": "dial_not_at_start",
                            "reason": reason,
                            "problem": dial_problem,
                            "dial_reading": dial_reading,
                            "alpha_initial": spec.alpha,
                        },
                    )
                )
            self.store.write_transition(conn, row.id, row.revision, t.state, (*t.records, *extra))
            recorded.append(trial_id)

        # The trial's row and the session's move to ``running`` commit together: a start
        # cut by a crash leaves both (the trial is found interrupted at restart and the
        # step waits for a re-run) or neither (the session is still ready).
        recorded: list[int] = []
        try:
            trial_id = self.control.start_trial(
                spec, study=study, override_dial=override_dial, with_trial=record_start
            )
        except DialNotAtStartError as exc:
            raise ConflictError(
                f"{exc}; or start anyway with override_dial and a reason (a deviation)"
            ) from exc
        except (StaleSessionError, IntegrityError) as exc:
            raise ConflictError(
                f"session {row.id} changed meanwhile; reload and try again"
            ) from exc
        except TransitionError as exc:
            raise ConflictError(str(exc)) from exc
        except Exception as exc:
            if recorded:  # stored, then the loop refused it: the trial is closed as aborted
                self._end_cut_start(row.id, recorded[0])
            if isinstance(exc, ServiceError):
                raise ConflictError(str(exc)) from exc
            raise
        self._newest_trial = (row.id, trial_id, step)

    def _end_cut_start(self, session_id: int, trial_id: int) -> None:
        """A stored start the loop did not begin: the session hears its trial was aborted."""
        current = self._row(session_id)
        if current.state.stage == "running" and current.state.trial_id == trial_id:
            action = Action("trial_ended", trial_id=trial_id, status="aborted", grasp_success=None)
            self._transition(current, action)

    def _stop_trial(self, row: SessionRow) -> None:
        if row.state.stage != "running":
            raise ConflictError("no trial of this session is running")
        if self.control is None or self.control.current_trial_id != row.state.trial_id:
            raise ConflictError(
                f"trial {row.state.trial_id} is not running on the robot; it will be "
                "found interrupted"
            )
        try:
            self.control.stop_trial("aborted")
        except ServiceError as exc:
            raise ConflictError(str(exc)) from exc

    def _on_trial_end(self, trial_id: int, status: str, grasp_success: bool | None) -> None:
        """The control service closed a trial: move its session on (supervisor thread)."""
        with self._lock:
            # Only the session running this trial is read (not every active one, with its plan).
            for row in self.store.running_sessions(trial_id):
                action = Action(
                    "trial_ended",
                    trial_id=trial_id,
                    status=status,
                    grasp_success=grasp_success,
                )
                self._transition(row, action)
                return

    def blind_sessions(self, participant_id: int | None = None) -> list[int]:
        """Active sessions (of a participant) whose experimenter is blind to alpha right now."""
        return [
            row.id
            for row in self.store.sessions("active")
            if (participant_id is None or row.participant_id == participant_id)
            and is_blind(runner.current_step(row.plan, row.state), row.state)
        ]

    def refuse_while_blind(self, what: str, participant_id: int | None = None) -> None:
        """``ConflictError`` when showing ``what`` (which holds alphas) would unblind someone."""
        blind = self.blind_sessions(participant_id)
        if blind:
            ids = ", ".join(map(str, blind))
            raise ConflictError(
                f"{what} shows every alpha, and session {ids} is in the blind perception "
                "test: open it after the test, or unblind the session (with a reason) first"
            )

    def mask_trials(self, trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Trials as the panel may list them: perception-test alphas hidden while blind."""
        unblinded: dict[int, bool] = {}
        out = []
        for trial in trials:
            sid = trial.get("session_id")
            if trial.get("phase") == "perception" and sid is not None:
                if sid not in unblinded:
                    row = self.store.session(sid)
                    unblinded[sid] = row is not None and row.state.unblinded
                if not unblinded[sid]:
                    out.append({**trial, **dict.fromkeys(BLINDED_TRIAL_FIELDS), "blinded": True})
                    continue
            out.append(trial)
        return out

    # -- the tablet -------------------------------------------------------------------------

    def pair_tablet(self, session_id: int, base_url: str) -> Pairing:
        """A new token for the session's tablet (the old one stops working)."""
        token = secrets.token_urlsafe(24)
        with self._lock:
            row = self._row(session_id)
            if row.status != "active":
                raise ConflictError(f"session {session_id} is completed")
            record = runner.Record(
                EventKind.TABLET_PAIRED, {"replaced": row.tablet_token_sha256 is not None}
            )
            self._save(row, row.state, [record], tablet_token_sha256=token_sha256(token))
            self._tablet_seen.pop(session_id, None)
        url = f"{base_url.rstrip('/')}/tablet/{session_id}#token={token}"
        return Pairing(session_id, token, url)

    def _authorize_tablet(self, session_id: int, token: str | None) -> SessionRow:
        if not token:
            raise TabletUnauthorizedError("this tablet is not paired (no token)")
        digest = token_sha256(token)
        row = self.store.session(session_id)
        if (
            row is not None
            and row.tablet_token_sha256 is not None
            and hmac.compare_digest(row.tablet_token_sha256, digest)
        ):
            return row
        if self.store.session_ids_with_token(digest):
            raise TabletForbiddenError("this tablet is paired with another session")
        raise TabletUnauthorizedError("this tablet's pairing is not valid (pair it again)")

    def tablet_screen(self, session_id: int, token: str | None) -> dict[str, Any]:
        """What the session's tablet shows now: one question set, or a neutral waiting screen."""
        row = self._authorize_tablet(session_id, token)
        self._tablet_seen[session_id] = time.monotonic()
        if row.state.completed:
            return {"state": "done", "message": "Thank you! The study is complete."}
        step = runner.current_step(row.plan, row.state)
        if row.state.paused or row.state.stage != "awaiting_tablet" or step is None:
            return {
                "state": "waiting",
                "message": "Thank you. Please wait; the experimenter will let you know "
                "when there are questions.",
            }
        pending = self._pending_instruments(row, step)
        if not pending:  # every screen saved; the transition is stored with the last one
            return {"state": "waiting", "message": "Thank you. Please wait."}
        if self._survey_blocked(row) is not None:  # the panel says why; the tablet waits
            return {
                "state": "waiting",
                "message": "Thank you. Please wait; the experimenter will let you know "
                "when there are questions.",
            }
        instrument = INSTRUMENTS[pending[0]]
        number = len(step.instruments) - len(pending) + 1
        return {
            "state": "question",
            "screen": {
                "key": screen_key(step.id, instrument.id),
                "step_id": step.id,
                "number": number,
                "total": len(step.instruments),
                "instrument": instrument.to_json(),
            },
        }

    def _pending_instruments(self, row: SessionRow, step: Step) -> list[str]:
        answered = answers_by_instrument(self.store.answers(row.id, step.id))
        return [i for i in step.instruments if i not in answered]

    def submit_answers(
        self,
        session_id: int,
        token: str | None,
        key: str,
        instrument_hash: str,
        answers: Mapping[str, object],
    ) -> dict[str, Any]:
        """Store one screen's answers (committed before this returns); a repeat does no harm."""
        step_id, _, instrument_id = key.partition("#")
        with self._lock:
            row = self._authorize_tablet(session_id, token)
            try:
                step = row.plan.step(step_id)
            except KeyError:
                step = None
            if step is None or step.kind != "survey" or instrument_id not in step.instruments:
                raise InvalidError(f"no question set {key!r} in this session's plan")
            instrument = INSTRUMENTS[instrument_id]
            try:
                given = validate_answers(instrument, answers)
            except AnswerError as exc:
                raise InvalidError(str(exc)) from exc
            stored = answers_by_instrument(self.store.answers(row.id, step.id))
            if instrument_id in stored:
                if stored[instrument_id] == given:
                    return {"saved": True, "duplicate": True}
                raise ConflictError("these questions were answered already (with other answers)")
            current = runner.current_step(row.plan, row.state)
            if (
                current is None
                or current.id != step.id
                or row.state.stage != "awaiting_tablet"
                or row.state.paused
            ):
                raise ConflictError("these questions are not open now")
            blocked = self._survey_blocked(row)
            if blocked is not None:
                raise ConflictError(
                    f"these questions are not open: the record of a trial they rate is not "
                    f"whole ({blocked}); re-run it first"
                )
            if instrument_hash != instrument.hash:
                raise ConflictError(
                    "the questionnaire was changed since the tablet loaded it; reload the page"
                )
            pending = self._pending_instruments(row, step)
            if pending[0] != instrument_id:
                raise ConflictError(f"answer {pending[0]!r} first")
            rows = [
                Answer(
                    instrument=instrument.id,
                    instrument_hash=instrument.hash,
                    item=item.id,
                    item_position=position,
                    raw=given[item.id],
                    score=score(instrument, item.id, given[item.id]),
                )
                for position, item in enumerate(instrument.items, start=1)
            ]
            about = self.store.accepted_trial(row.id, step.about_step) if step.about_step else None
            record = runner.Record(
                EventKind.SURVEY_SAVED,
                {"step": step.id, "instrument": instrument.id, "items": len(rows)},
            )
            saved = (step.id, step.round, about, rows)
            if len(pending) == 1:  # the last screen of the step: the step is done with it
                t = runner.apply(row.plan, row.state, Action("survey_completed"))
                self._save(row, t.state, (record, *t.records), answers=saved)
                self._sync_arm(row.id)
            else:
                self._save(row, row.state, [record], answers=saved)
        return {"saved": True, "duplicate": False}

    def _tablet_progress(self, row: SessionRow) -> dict[str, Any]:
        seen = self._tablet_seen.get(row.id)
        step = runner.current_step(row.plan, row.state)
        out: dict[str, Any] = {
            "paired": row.tablet_token_sha256 is not None,
            "paired_at": row.tablet_paired_at,
            "last_seen_s": None if seen is None else round(time.monotonic() - seen, 1),
            "screen": None,
        }
        if step is not None and step.kind == "survey":
            pending = self._pending_instruments(row, step)
            out["screen"] = {
                "answered": len(step.instruments) - len(pending),
                "total": len(step.instruments),
                "waiting_for": pending[0] if pending else None,
            }
        return out


def _guidance(step: Step | None, state: SessionState, *, blocked: bool = False) -> dict[str, Any]:
    """What the experimenter does now, in words."""
    if step is None:
        return {"headline": "The session is completed. Export the data from the panel."}
    if state.paused:
        return {"headline": "The session is paused. Resume when ready.", "script": None}
    headlines = {
        ("instruction", "ready"): "Read the script aloud, then continue.",
        ("trial", "ready"): "Place the object as shown, then start the trial.",
        ("trial", "running"): "The trial runs. Stop it only if something goes wrong.",
        ("trial", "review"): "The trial ended. Confirm whether the grasp succeeded.",
        ("trial", "confirmed"): "Continue, or repeat this training trial.",
        ("trial", "interrupted"): "The trial was interrupted: re-run it (say why) or skip it.",
        ("survey", "awaiting_tablet"): "Hand over the tablet and wait for the answers.",
    }
    headline = headlines.get((step.kind, state.stage), state.stage)
    if blocked:
        headline = (
            "The record of a trial these questions rate is not whole (see below): re-run it "
            "(say why) before the participant rates it."
        )
    proposal = None
    if state.stage == "review":
        proposal = (
            "The robot reports a successful grasp."
            if state.proposed_success
            else "The robot reports a failed grasp."
            if state.proposed_success is False
            else "The robot cannot tell; decide."
        )
    return {
        "headline": headline,
        "script": step.script,
        "placement": step.placement if step.kind == "trial" else None,
        "proposal": proposal,
    }
