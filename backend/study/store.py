"""The study's rows: participants, sessions, survey responses and the runner's events.

Every write commits before it returns, so what the panel or the tablet was
told is stored. A session's transition (its new state, the events it
records, a confirmed trial's success, survey answers) is one transaction:
either all of it is stored or none.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Engine, bindparam, func, insert, select, update
from sqlalchemy.exc import IntegrityError

from backend.storage.models import (
    PARTICIPANT_COLUMNS,
    Event,
    Participant,
    StudySession,
    SurveyResponse,
    Trial,
)
from backend.study.plan import Plan, load_plan
from backend.study.runner import Record, SessionState
from backend.vocabulary import EventKind, SessionStage, SessionStatus, checked


def utcnow() -> dt.datetime:
    """Now, aware, in UTC."""
    return dt.datetime.now(dt.UTC)


class CodeTakenError(ValueError):
    """A participant with that code is enrolled already."""


class StaleSessionError(RuntimeError):
    """The session changed since the request was made (its revision moved on)."""


@dataclass(frozen=True)
class SessionRow:
    """A session as stored, with its participant's plan."""

    id: int
    participant_id: int
    participant_code: str
    status: str
    state: SessionState
    revision: int
    plan: Plan
    tablet_token_sha256: str | None
    tablet_paired_at: dt.datetime | None
    started_at: dt.datetime
    updated_at: dt.datetime
    ended_at: dt.datetime | None


@dataclass(frozen=True)
class Answer:
    """One item's answer, ready to store."""

    instrument: str
    instrument_hash: str
    item: str
    item_position: int
    raw: str
    score: float | None


class StudyStore:
    """Reads and writes the study's tables on ``engine``."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        #: Each participant's parsed plan with the stored JSON it was parsed from.
        self._plans: dict[int, tuple[Any, Plan]] = {}

    # -- participants ---------------------------------------------------------------------

    def add_participant(self, code: str, plan: Plan, notes: str) -> dict[str, Any]:
        """Enrol ``code`` with its drawn ``plan``; ``CodeTakenError`` if the code exists."""
        values = {
            "code": code,
            "seed": plan.seed,
            "plan_generator": plan.generator,
            "plan_version": plan.plan_version,
            "plan": plan.to_json_dict(),
            "notes": notes,
            "created_at": utcnow(),
        }
        try:
            with self.engine.begin() as conn:
                pid = conn.execute(
                    insert(Participant).values(**values).returning(Participant.id)
                ).scalar_one()
        except IntegrityError as exc:
            raise CodeTakenError(f"participant code {code!r} is enrolled already") from exc
        return {"id": int(pid), **values}

    def participant(self, participant_id: int) -> dict[str, Any] | None:
        """One participant (with the plan), or None."""
        with self.engine.connect() as conn:
            row = conn.execute(
                select(*Participant.__table__.c).where(Participant.id == participant_id)
            ).first()
        return None if row is None else {c: getattr(row, c) for c in PARTICIPANT_COLUMNS}

    def participants(self) -> list[dict[str, Any]]:
        """Every participant (without plans), newest first, with their sessions' ids."""
        cols = [getattr(Participant, c) for c in PARTICIPANT_COLUMNS if c != "plan"]
        with self.engine.connect() as conn:
            rows = conn.execute(select(*cols).order_by(Participant.id.desc())).all()
            sessions = conn.execute(
                select(StudySession.participant_id, StudySession.id, StudySession.status)
            ).all()
        by_participant: dict[int, list[dict[str, Any]]] = {}
        for pid, sid, status in sessions:
            by_participant.setdefault(pid, []).append({"id": sid, "status": status})
        return [{**row._asdict(), "sessions": by_participant.get(row.id, [])} for row in rows]

    # -- sessions -------------------------------------------------------------------------

    def add_session(
        self, participant_id: int, state: SessionState, records: Iterable[Record]
    ) -> int:
        """Start a session at ``state`` and store its first events; return its id."""
        now = utcnow()
        with self.engine.begin() as conn:
            sid = conn.execute(
                insert(StudySession)
                .values(
                    participant_id=participant_id,
                    status=SessionStatus.ACTIVE,
                    revision=0,
                    started_at=now,
                    updated_at=now,
                    **_state_columns(state),
                )
                .returning(StudySession.id)
            ).scalar_one()
            _add_events(conn, int(sid), None, records, now)
        return int(sid)

    def session(self, session_id: int) -> SessionRow | None:
        """One session with its participant's plan, or None."""
        with self.engine.connect() as conn:
            row = conn.execute(_ONE_SESSION_SELECT, {"session_id": session_id}).first()
        return None if row is None else self._session_row(row)

    def _session_row(self, row: Any) -> SessionRow:
        """A session row (joined with its participant's code and plan) as a ``SessionRow``.

        A participant's plan is drawn once and never rewritten, but parsing it is most of the
        cost of reading a session: the parsed plan is kept per participant with the stored JSON
        it came from, and used again only when the stored JSON read now is equal to it.
        """
        stored = row.participant_plan
        known = self._plans.get(row.participant_id)
        if known is not None and known[0] == stored:
            plan = known[1]
        else:
            plan = load_plan(stored)
            self._plans[row.participant_id] = (stored, plan)
        return _session_from_row(row, plan)

    def sessions(self, status: str | None = None) -> list[SessionRow]:
        """Every session (of ``status``), oldest first."""
        query = _SESSION_SELECT.order_by(StudySession.id)
        if status is not None:
            query = query.where(StudySession.status == status)
        with self.engine.connect() as conn:
            return [self._session_row(r) for r in conn.execute(query)]

    def running_sessions(self, trial_id: int) -> list[SessionRow]:
        """The active sessions running trial ``trial_id`` (one in practice), oldest first."""
        with self.engine.connect() as conn:
            return [
                self._session_row(r) for r in conn.execute(_RUNNING_SELECT, {"trial_id": trial_id})
            ]

    def session_ids_with_token(self, token_sha256: str) -> list[int]:
        """The sessions whose tablet token has this hash (at most one in practice)."""
        with self.engine.connect() as conn:
            return [
                int(i)
                for i in conn.scalars(
                    select(StudySession.id).where(StudySession.tablet_token_sha256 == token_sha256)
                )
            ]

    def save_transition(
        self,
        session_id: int,
        expected_revision: int,
        state: SessionState,
        records: Sequence[Record],
        *,
        confirm_trial: tuple[int, bool] | None = None,
        answers: tuple[str, int | None, int | None, Sequence[Answer]] | None = None,
        tablet_token_sha256: str | None = None,
    ) -> int:
        """Store one transition atomically; return the new revision.

        ``answers`` is ``(step_id, round, trial_id, answers)`` to insert with it.
        ``StaleSessionError`` when the session's revision is no longer
        ``expected_revision`` (someone else moved it first).
        """
        with self.engine.begin() as conn:
            return self.write_transition(
                conn,
                session_id,
                expected_revision,
                state,
                records,
                confirm_trial=confirm_trial,
                answers=answers,
                tablet_token_sha256=tablet_token_sha256,
            )

    def write_transition(
        self,
        conn: Connection,
        session_id: int,
        expected_revision: int,
        state: SessionState,
        records: Sequence[Record],
        *,
        confirm_trial: tuple[int, bool] | None = None,
        answers: tuple[str, int | None, int | None, Sequence[Answer]] | None = None,
        tablet_token_sha256: str | None = None,
    ) -> int:
        """``save_transition`` inside the caller's transaction ``conn`` (it commits or not)."""
        now = utcnow()
        values: dict[str, Any] = {
            **_state_columns(state),
            "revision": expected_revision + 1,
            "updated_at": now,
            "status": SessionStatus.COMPLETED if state.completed else SessionStatus.ACTIVE,
            # A completed session keeps the moment it was completed (the blinding switch
            # still works on it).
            "ended_at": func.coalesce(StudySession.ended_at, now) if state.completed else None,
        }
        if tablet_token_sha256 is not None:
            values["tablet_token_sha256"] = tablet_token_sha256
            values["tablet_paired_at"] = now
        changed = conn.execute(
            update(StudySession)
            .where(
                StudySession.id == session_id,
                StudySession.revision == expected_revision,
            )
            .values(**values)
        ).rowcount
        if changed != 1:
            raise StaleSessionError(
                f"session {session_id} changed meanwhile; reload it and try again"
            )
        trial_id = confirm_trial[0] if confirm_trial else state.trial_id
        _add_events(conn, session_id, trial_id, records, now)
        if confirm_trial is not None:
            conn.execute(
                update(Trial)
                .where(Trial.id == confirm_trial[0])
                .values(success_confirmed=confirm_trial[1])
            )
        if answers is not None:
            step_id, round_, about_trial, items = answers
            conn.execute(
                insert(SurveyResponse),
                [
                    {
                        "session_id": session_id,
                        "step": step_id,
                        "round": round_,
                        "trial_id": about_trial,
                        "instrument": a.instrument,
                        "instrument_hash": a.instrument_hash,
                        "item": a.item,
                        "item_position": a.item_position,
                        "raw": a.raw,
                        "score": a.score,
                        "answered_at": now,
                    }
                    for a in items
                ],
            )
        return expected_revision + 1

    # -- answers and trials ---------------------------------------------------------------

    def answers(self, session_id: int, step_id: str | None = None) -> list[dict[str, Any]]:
        """Stored answers of a session (of one step), in the order they were stored."""
        query = (
            select(*SurveyResponse.__table__.c)
            .where(SurveyResponse.session_id == session_id)
            .order_by(SurveyResponse.id)
        )
        if step_id is not None:
            query = query.where(SurveyResponse.step == step_id)
        with self.engine.connect() as conn:
            rows = conn.execute(query).all()
        return [
            {
                "step": r.step,
                "instrument": r.instrument,
                "instrument_hash": r.instrument_hash,
                "item": r.item,
                "item_position": r.item_position,
                "raw": r.raw,
                "score": r.score,
                "round": r.round,
                "trial_id": r.trial_id,
            }
            for r in rows
        ]

    def trial_status(self, trial_id: int) -> str | None:
        """The stored status of a trial (None if there is no such trial)."""
        with self.engine.connect() as conn:
            return conn.scalar(select(Trial.status).where(Trial.id == trial_id))

    def trial_outcome(self, trial_id: int) -> tuple[str | None, bool | None]:
        """A trial's stored status and grasp verdict; ``(None, None)`` if there is no such trial."""
        with self.engine.connect() as conn:
            row = conn.execute(
                select(Trial.status, Trial.grasp_success).where(Trial.id == trial_id)
            ).first()
        return (None, None) if row is None else (row.status, row.grasp_success)

    def session_trials(self, session_id: int) -> list[dict[str, Any]]:
        """A session's trials in order, with what the runner needs to show them."""
        cols = (
            Trial.id,
            Trial.step,
            Trial.phase,
            Trial.attempt,
            Trial.status,
            Trial.grasp_success,
            Trial.success_confirmed,
            Trial.alpha_shown,
            Trial.duration_s,
            Trial.path_length_m,
        )
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(*cols).where(Trial.session_id == session_id).order_by(Trial.id)
            ).all()
        return [r._asdict() for r in rows]

    def trial_proxies(self, trial_ids: list[int]) -> dict[int, tuple[str | None, float | None]]:
        """Each trial's phase and agency proxy (its mean theta_d, rad)."""
        if not trial_ids:
            return {}
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(Trial.id, Trial.phase, Trial.theta_d_mean_rad).where(Trial.id.in_(trial_ids))
            ).all()
        return {int(r.id): (r.phase, r.theta_d_mean_rad) for r in rows}

    def accepted_trial(self, session_id: int, step_id: str) -> int | None:
        """The newest confirmed trial of a step (the one a survey asks about), or None."""
        with self.engine.connect() as conn:
            return conn.scalar(
                select(Trial.id)
                .where(
                    Trial.session_id == session_id,
                    Trial.step == step_id,
                    Trial.success_confirmed.is_not(None),
                )
                .order_by(Trial.id.desc())
                .limit(1)
            )

    def events(
        self, session_id: int, limit: int = 200, kind: str | None = None
    ) -> list[dict[str, Any]]:
        """A session's newest events (of ``kind``: step actions, deviations ...), newest first."""
        query = select(*Event.__table__.c).where(Event.session_id == session_id)
        if kind is not None:
            query = query.where(Event.kind == kind)
        with self.engine.connect() as conn:
            rows = conn.execute(query.order_by(Event.id.desc()).limit(limit)).all()
        return [
            {"id": r.id, "at": r.at, "kind": r.kind, "trial_id": r.trial_id, "detail": r.detail}
            for r in rows
        ]


def _state_columns(state: SessionState) -> dict[str, Any]:
    return {
        "step_index": state.step_index,
        "stage": checked(SessionStage, state.stage),
        "attempt": state.attempt,
        "trial_id": state.trial_id,
        "proposed_success": state.proposed_success,
        "paused": state.paused,
        "unblinded": state.unblinded,
    }


#: A session joined with its participant's code and plan (built once, not per read).
_SESSION_SELECT = select(
    *StudySession.__table__.c,
    Participant.code.label("participant_code"),
    Participant.plan.label("participant_plan"),
).join(Participant, Participant.id == StudySession.participant_id)
_ONE_SESSION_SELECT = _SESSION_SELECT.where(StudySession.id == bindparam("session_id"))
_RUNNING_SELECT = _SESSION_SELECT.where(
    StudySession.status == SessionStatus.ACTIVE,
    StudySession.stage == SessionStage.RUNNING,
    StudySession.trial_id == bindparam("trial_id"),
).order_by(StudySession.id)


def _session_from_row(row: Any, plan: Plan) -> SessionRow:
    state = SessionState(
        step_index=row.step_index,
        stage=SessionStage(row.stage),
        attempt=row.attempt,
        trial_id=row.trial_id,
        proposed_success=row.proposed_success,
        paused=bool(row.paused),
        unblinded=bool(row.unblinded),
    )
    return SessionRow(
        id=row.id,
        participant_id=row.participant_id,
        participant_code=row.participant_code,
        status=row.status,
        state=state,
        revision=row.revision,
        plan=plan,
        tablet_token_sha256=row.tablet_token_sha256,
        tablet_paired_at=row.tablet_paired_at,
        started_at=row.started_at,
        updated_at=row.updated_at,
        ended_at=row.ended_at,
    )


def _add_events(
    conn: Connection,
    session_id: int,
    trial_id: int | None,
    records: Iterable[Record],
    at: dt.datetime,
) -> None:
    rows = [
        {
            "session_id": session_id,
            "trial_id": trial_id,
            "at": at,
            "t": None,
            "kind": checked(EventKind, r.kind),
            "detail": dict(r.detail),
        }
        for r in records
    ]
    if rows:
        conn.execute(insert(Event), rows)


def answers_by_instrument(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, str]]:
    """Stored answers grouped as ``{instrument: {item: raw}}``."""
    out: dict[str, dict[str, str]] = {}
    for r in rows:
        out.setdefault(r["instrument"], {})[r["item"]] = r["raw"]
    return out
