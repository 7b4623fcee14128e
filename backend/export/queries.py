"""The export's queries: one ``SELECT`` per file, and perception.csv's rows.

The rows of perception.csv come from each session's plan and the study's rules
(``backend.study.rounds``: the accepted trial of each step, the answer and whether it
is right); everything else is a select on the models.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from typing import Any

from sqlalchemy import Engine, Select, Table, case, func, select

from backend.export.codebook import DEMOGRAPHIC_ITEMS, FILE_COLUMNS
from backend.storage.models import (
    Participant,
    StudySession,
    SurveyResponse,
    Trial,
)
from backend.study.instruments import DEMOGRAPHICS
from backend.study.plan import PlanError, load_plan
from backend.study.rounds import (
    RoundSteps,
    accepted_trials,
    answer_is_correct,
    perception_answers,
    plan_rounds,
)

log = logging.getLogger("backend.export.csv")

# -- generic route (every file but samples; samples on other databases) -------------------


def _table(model: type[Any]) -> Table:
    """The ``Table`` of a declarative model (typed for mypy)."""
    table: Table = model.__table__
    return table


def _sessions_of_trials(trial_ids: Sequence[int]) -> Select[Any]:
    """The ids of the sessions the trials ``trial_ids`` belong to (a subquery)."""
    trials_t = _table(Trial)
    return select(trials_t.c.session_id).where(
        trials_t.c.id.in_(trial_ids), trials_t.c.session_id.is_not(None)
    )


def _participants_select(in_sessions: Select[Any] | None) -> Select[Any]:
    """participants.csv: each participant with the demographics of their newest session.

    The demographics answers are pivoted in SQL (one column per item), from the
    newest of the participant's sessions that has any demographics answer.
    ``in_sessions`` (a subquery of session ids) limits it to those sessions'
    participants.
    """
    p, s, sr = _table(Participant), _table(StudySession), _table(SurveyResponse)
    is_demographics = sr.c.instrument == DEMOGRAPHICS.id
    newest = (
        select(s.c.participant_id, func.max(sr.c.session_id).label("session_id"))
        .select_from(sr.join(s, s.c.id == sr.c.session_id))
        .where(is_demographics)
        .group_by(s.c.participant_id)
        .subquery("demographics_session")
    )
    answers = (
        select(
            sr.c.session_id,
            *(
                func.max(case((sr.c.item == item, sr.c.raw))).label(item)
                for item in DEMOGRAPHIC_ITEMS
            ),
            func.max(sr.c.instrument_hash).label("demographics_instrument_hash"),
        )
        .where(is_demographics)
        .group_by(sr.c.session_id)
        .subquery("demographics")
    )
    stmt = (
        select(
            p.c.id,
            p.c.code,
            p.c.seed,
            p.c.plan_generator,
            p.c.plan_version,
            p.c.created_at,
            *(answers.c[item] for item in DEMOGRAPHIC_ITEMS),
            answers.c.demographics_instrument_hash,
        )
        .select_from(
            p.outerjoin(newest, newest.c.participant_id == p.c.id).outerjoin(
                answers, answers.c.session_id == newest.c.session_id
            )
        )
        .order_by(p.c.id)
    )
    if in_sessions is not None:
        stmt = stmt.where(p.c.id.in_(select(s.c.participant_id).where(s.c.id.in_(in_sessions))))
    return stmt


def _sessions_select(where: Any) -> Select[Any]:
    """sessions.csv: every session column but the token's hash, with the participant's code."""
    s, p = _table(StudySession), _table(Participant)
    cols = [s.c[name] for name in FILE_COLUMNS["sessions.csv"][:-1]]
    stmt = (
        select(*cols, p.c.code.label("participant_code"))
        .select_from(s.outerjoin(p, p.c.id == s.c.participant_id))
        .order_by(s.c.id)
    )
    return stmt if where is None else stmt.where(where)


def _trials_select(where: Any) -> Select[Any]:
    """trials.csv: every trial column, with the code of the session's participant."""
    t, s, p = _table(Trial), _table(StudySession), _table(Participant)
    cols = [t.c[name] for name in FILE_COLUMNS["trials.csv"][:-1]]
    stmt = (
        select(*cols, p.c.code.label("participant_code"))
        .select_from(
            t.outerjoin(s, s.c.id == t.c.session_id).outerjoin(p, p.c.id == s.c.participant_id)
        )
        .order_by(t.c.id)
    )
    return stmt if where is None else stmt.where(where)


def _survey_select(where: Any) -> Select[Any]:
    """survey_responses.csv: every response column, with the participant's code."""
    sr, s, p = _table(SurveyResponse), _table(StudySession), _table(Participant)
    stmt = (
        select(*sr.columns, p.c.code.label("participant_code"))
        .select_from(
            sr.outerjoin(s, s.c.id == sr.c.session_id).outerjoin(p, p.c.id == s.c.participant_id)
        )
        .order_by(sr.c.id)
    )
    return stmt if where is None else stmt.where(where)


def _session_rounds(session_id: int, plan_json: Any) -> list[RoundSteps]:
    """The perception rounds of a session's stored plan (none, logged, if it cannot be read)."""
    if plan_json is None:
        return []
    try:
        return plan_rounds(load_plan(plan_json))
    except PlanError as exc:
        log.warning("perception.csv: session %s left out: %s", session_id, exc)
        return []


def perception_rows(
    engine: Engine, where: Any, chunk_sessions: int = 200
) -> Iterator[tuple[Any, ...]]:
    """perception.csv's rows (Python values): one per round of every session, in order.

    From each session's plan and the database. Sessions are read
    ``chunk_sessions`` at a time; for each chunk one query finds the accepted
    trials and one the answers, on a second connection (the first one is
    streaming the sessions).
    """
    s, p = _table(StudySession), _table(Participant)
    stmt = (
        select(s.c.id, p.c.code, p.c.plan)
        .select_from(s.outerjoin(p, p.c.id == s.c.participant_id))
        .order_by(s.c.id)
    )
    if where is not None:
        stmt = stmt.where(where)
    with engine.connect() as conn, engine.connect() as lookup:
        result = conn.execution_options(stream_results=True, yield_per=chunk_sessions).execute(stmt)
        for part in result.partitions():
            sessions = [
                (int(sid), code, _session_rounds(int(sid), plan)) for sid, code, plan in part
            ]
            session_ids = [sid for sid, _, rounds in sessions if rounds]
            trial_steps = {
                step
                for _, _, rounds in sessions
                for r in rounds
                for step in (r.first_step, r.second_step)
                if step is not None
            }
            survey_steps = {
                r.survey_step for _, _, rounds in sessions for r in rounds if r.survey_step
            }
            accepted = accepted_trials(lookup, session_ids, trial_steps)
            answers = perception_answers(lookup, session_ids, survey_steps)
            lookup.rollback()  # end the lookup's read transaction between chunks
            for sid, code, rounds in sessions:
                for r in rounds:
                    answer = None if r.survey_step is None else answers.get((sid, r.survey_step))
                    yield (
                        sid,
                        code,
                        r.round,
                        r.alpha_first,
                        r.alpha_second,
                        r.delta,
                        None if r.first_step is None else accepted.get((sid, r.first_step)),
                        None if r.second_step is None else accepted.get((sid, r.second_step)),
                        answer,
                        str(r.correct_answer),
                        answer_is_correct(answer, r),
                    )
