"""The study's rules the export asks about: its perception rounds, accepted trials, answers.

Which trial of a step counts (the accepted one), which round a plan holds with which
trial and survey steps, and whether a perception answer is right are the study's
decisions, not the export's; ``backend.export`` calls these functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

from sqlalchemy import Connection, Table, func, select

from backend.storage.models import SurveyResponse, Trial
from backend.study.instruments import PERCEPTION
from backend.study.plan import Plan

#: The perception test's comparison item ("Which trial had more assistance?").
PERCEPTION_ITEM: Final = "more_assistance"
assert PERCEPTION_ITEM in {i.id for i in PERCEPTION.items}


def _table(model: type[Any]) -> Table:
    table: Table = model.__table__
    return table


@dataclass(frozen=True)
class RoundSteps:
    """One perception round of a plan and the ids of its steps (None when the plan lacks one)."""

    round: int
    alpha_first: float
    alpha_second: float
    delta: float
    correct_answer: str
    first_step: str | None
    second_step: str | None
    survey_step: str | None


def plan_rounds(plan: Plan) -> list[RoundSteps]:
    """The perception rounds of ``plan`` with their trial and survey step ids, in round order."""
    trial_steps: dict[tuple[int, int], str] = {}
    survey_steps: dict[int, str] = {}
    for step in plan.steps:
        if step.round is None:
            continue
        if step.kind == "trial" and step.pair_position is not None:
            trial_steps[(step.round, step.pair_position)] = step.id
        elif step.kind == "survey" and PERCEPTION.id in step.instruments:
            survey_steps[step.round] = step.id
    return [
        RoundSteps(
            round=r.round,
            alpha_first=r.alpha_first,
            alpha_second=r.alpha_second,
            delta=r.delta,
            correct_answer=r.correct_answer,
            first_step=trial_steps.get((r.round, 1)),
            second_step=trial_steps.get((r.round, 2)),
            survey_step=survey_steps.get(r.round),
        )
        for r in sorted(plan.perception_rounds, key=lambda r: r.round)
    ]


def accepted_trials(
    conn: Connection, session_ids: Sequence[int], steps: set[str]
) -> dict[tuple[int, str], int]:
    """{(session_id, step): the accepted trial} among ``steps`` of the sessions.

    Accepted: ``success_confirmed`` set; of several, the newest attempt (then the newest id).
    """
    if not session_ids or not steps:
        return {}
    t = _table(Trial)
    stmt = (
        select(t.c.session_id, t.c.step, t.c.id)
        .where(
            t.c.session_id.in_(session_ids),
            t.c.step.in_(sorted(steps)),
            t.c.success_confirmed.is_not(None),
        )
        .order_by(t.c.session_id, t.c.step, func.coalesce(t.c.attempt, 0).desc(), t.c.id.desc())
    )
    out: dict[tuple[int, str], int] = {}
    for session_id, step, trial_id in conn.execute(stmt):
        out.setdefault((int(session_id), str(step)), int(trial_id))
    return out


def perception_answers(
    conn: Connection, session_ids: Sequence[int], steps: set[str]
) -> dict[tuple[int, str], str]:
    """{(session_id, survey step): raw answer of the comparison item} of the sessions."""
    if not session_ids or not steps:
        return {}
    sr = _table(SurveyResponse)
    stmt = select(sr.c.session_id, sr.c.step, sr.c.raw).where(
        sr.c.session_id.in_(session_ids),
        sr.c.step.in_(sorted(steps)),
        sr.c.instrument == PERCEPTION.id,
        sr.c.item == PERCEPTION_ITEM,
    )
    return {(int(sid), str(step)): str(raw) for sid, step, raw in conn.execute(stmt)}


def answer_is_correct(answer: str | None, round_steps: RoundSteps) -> bool | None:
    """Whether a perception answer is right for its round (None: not answered)."""
    return None if answer is None else answer == round_steps.correct_answer
