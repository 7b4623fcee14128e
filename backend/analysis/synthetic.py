"""A synthetic study in a real database: every participant's plan, trials, answers, outcomes.

``build_synthetic_study(engine, participants=24)`` enrols participants with
plans from ``backend.study.plan.draw_plan``, and stores for each a session
with one accepted trial per trial step of the plan (31: 744 for 24
participants), the demographics, and each perception round's comparison and
SoA answers, as the study runner would. The trial measures and answers follow
a simple model of the paper's findings (SoA falls as α rises, trajectories
shorten, disagreement grows; most preference trials keep α at 0.5), drawn
from ``seed``. A few trials are interrupted and re-run, and the last session
can be left incomplete, so the analysis has something to leave out.

No samples are stored: the analysis reads trial-level data only. It is SYNTHETIC
data, for the benchmark, the tests and the README's example figures; it says
nothing about people.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from backend.storage.models import (
    TRIAL_COLUMNS,
    Participant,
    StudySession,
    SurveyResponse,
    Trial,
)
from backend.study.instruments import DEMOGRAPHICS, INSTRUMENTS, PERCEPTION, SOA, score
from backend.study.plan import GENERATOR, PLAN_VERSION, Plan, Step, draw_plan

T0 = dt.datetime(2026, 12, 1, 9, 0, tzinfo=dt.UTC)


@dataclass
class SyntheticStudy:
    """What was stored: counts, for checks."""

    participants: int = 0
    trials: int = 0
    interrupted: int = 0
    answers: int = 0
    session_ids: list[int] = field(default_factory=list)


def _likert(rng: np.random.Generator, mean: float) -> int:
    return int(np.clip(np.rint(mean + rng.normal(0.0, 0.7)), 1, 5))


def _preference_alpha(rng: np.random.Generator) -> dict[str, Any]:
    """α of one preference trial: mostly kept at 0.5, sometimes one turn (to 1, to 0, a bit)."""
    u = rng.random()
    if u < 0.62:
        return {"alpha_mean": 0.5, "alpha_std": 0.0, "alpha_changes": 0, "range": 0.0}
    if u < 0.80:
        target, frac = 1.0, rng.uniform(0.85, 1.0)
    elif u < 0.85:
        target, frac = 0.0, 1.0
    else:
        target, frac = (
            float(np.clip(0.5 + rng.choice([-1, 1]) * rng.uniform(0.05, 0.35), 0, 1)),
            (rng.uniform(0.3, 0.9)),
        )
    mean = 0.5 * (1 - frac) + target * frac
    std = abs(target - 0.5) * float(np.sqrt(frac * (1 - frac)))
    changes = 1 if rng.random() < 0.9 else 2
    return {
        "alpha_mean": mean,
        "alpha_std": std,
        "alpha_changes": changes,
        "range": abs(target - 0.5),
    }


def _measures(step: Step, rng: np.random.Generator, soa_mean: float | None) -> dict[str, Any]:
    """The trial measures of one run of ``step``."""
    alpha = float(step.alpha or 0.0)
    out: dict[str, Any] = {"grasp_success": bool(rng.random() < 0.85)}
    if step.alpha_mode == "dial":
        pa = _preference_alpha(rng)
        alpha_mean = float(pa["alpha_mean"])
        out.update(
            alpha_mean=alpha_mean,
            alpha_std=float(pa["alpha_std"]),
            alpha_changes=int(pa["alpha_changes"]),
            alpha_start=0.5,
            alpha_min=min(0.5, alpha_mean),
            alpha_max=max(0.5, alpha_mean),
            alpha_final=alpha_mean,
            alpha_perceptible_change=bool(pa["range"] >= 0.2),
        )
        alpha = alpha_mean
    else:
        out.update(
            alpha_mean=alpha,
            alpha_std=0.0,
            alpha_changes=0,
            alpha_start=alpha,
            alpha_min=alpha,
            alpha_max=alpha,
            alpha_final=alpha,
            alpha_perceptible_change=False,
        )
    soa_term = 0.0 if soa_mean is None else 0.04 * (soa_mean - 3.0)
    own = max(0.12, 0.32 + 0.2 * (1 - alpha) + soa_term + rng.normal(0, 0.03))
    out.update(
        path_length_to_grasp_m=own,
        path_length_m=own + 0.05 + 0.08 + rng.normal(0, 0.005),  # the approach and the lift
        theta_d_mean_rad=max(0.0, 0.05 + 0.6 * alpha + rng.normal(0, 0.08)),
        duration_s=float(rng.uniform(8, 30)),
        samples_count=0,
    )
    return out


def _trial(s: Session, session_id: int, step: Step, at: dt.datetime, **kw: Any) -> int:
    fields: dict[str, Any] = {
        "task": step.task,
        "goal": step.goal,
        "alpha_mode": step.alpha_mode,
        "alpha_initial": step.alpha,
        "control_rate_hz": 500.0,
        "robot": "twin",
        "settings": {"synthetic": True},
        "session_id": session_id,
        "phase": step.phase,
        "step": step.id,
        "round": step.round,
        "pair_position": step.pair_position,
        "delta": step.delta,
        "alpha_shown": step.show_alpha,
        "data_collection": step.data_collection,
        "started_at": at,
        "ended_at": at + dt.timedelta(seconds=20),
        "status": "ok",
    }
    fields.update(kw)
    trial = Trial(**{k: v for k, v in fields.items() if k in TRIAL_COLUMNS})
    s.add(trial)
    s.flush()
    return int(trial.id)


def _answer(
    s: Session,
    session_id: int,
    step: str,
    instrument: str,
    answers: dict[str, str],
    at: dt.datetime,
    **kw: Any,
) -> int:
    inst = INSTRUMENTS[instrument]
    for position, (item, raw) in enumerate(answers.items(), start=1):
        s.add(
            SurveyResponse(
                session_id=session_id,
                step=step,
                instrument=instrument,
                instrument_hash=inst.hash,
                item=item,
                item_position=position,
                raw=raw,
                score=score(inst, item, raw),
                answered_at=at,
                **kw,
            )
        )
    return len(answers)


def _comparison(rng: np.random.Generator, delta: float, correct: str) -> str:
    """The perception answer: right more often as Δ grows (at Δ = 0 "equal" is right)."""
    p_right = min(0.95, 0.45 + 1.4 * delta)
    if rng.random() < p_right:
        return correct
    wrong = [a for a in ("first", "second", "equal") if a != correct]
    return str(rng.choice(wrong))


def _soa_answers(rng: np.random.Generator, alpha: float) -> tuple[dict[str, str], float]:
    """Raw SoA answers (intended asked negatively: raw = 6 − score) and their mean score."""
    mean = 4.6 - 2.8 * alpha
    scores = {item.id: _likert(rng, mean) for item in SOA.items}
    raw = {k: str(6 - v if k == "intended" else v) for k, v in scores.items()}
    return raw, float(np.mean(list(scores.values())))


def _participant(
    s: Session,
    rng: np.random.Generator,
    code: str,
    plan: Plan,
    start: dt.datetime,
    complete: bool,
    interrupt_p: float,
    study: SyntheticStudy,
) -> None:
    p = Participant(
        code=code,
        seed=plan.seed,
        plan_generator=GENERATOR,
        plan_version=PLAN_VERSION,
        plan=plan.to_json_dict(),
        notes="",
        created_at=start,
    )
    s.add(p)
    s.flush()
    steps = plan.steps if complete else plan.steps[: len(plan.steps) * 2 // 3]
    sess = StudySession(
        participant_id=p.id,
        status="completed" if complete else "active",
        step_index=len(steps),
        stage="done" if complete else "ready",
        attempt=1,
        paused=False,
        unblinded=False,
        revision=len(steps) * 3,
        started_at=start,
        updated_at=start + dt.timedelta(hours=1),
        ended_at=start + dt.timedelta(hours=1) if complete else None,
    )
    s.add(sess)
    s.flush()
    sid = int(sess.id)
    study.session_ids.append(sid)
    rounds = {r.round: r for r in plan.perception_rounds}
    rated: dict[int, int] = {}  # round -> the rated (second) trial
    soa_raw: dict[int, dict[str, str]] = {}  # round -> the SoA answers about it
    at = start
    for step in steps:
        at += dt.timedelta(minutes=1)
        if step.kind == "trial":
            soa_mean: float | None = None
            raw: dict[str, str] = {}
            if step.round is not None and step.pair_position == 2:
                raw, soa_mean = _soa_answers(rng, float(step.alpha or 0.0))
            attempt = 1
            if rng.random() < interrupt_p:
                _trial(s, sid, step, at, attempt=1, status="interrupted", ended_at=None)
                study.trials += 1
                study.interrupted += 1
                attempt = 2
            trial_id = _trial(
                s,
                sid,
                step,
                at,
                attempt=attempt,
                success_confirmed=True,
                **_measures(step, rng, soa_mean),
            )
            study.trials += 1
            if soa_mean is not None:  # the round's second trial: the one the SoA items rate
                rated[int(step.round or 0)] = trial_id
                soa_raw[int(step.round or 0)] = raw
        elif step.kind == "survey" and DEMOGRAPHICS.id in step.instruments:
            study.answers += _answer(
                s,
                sid,
                step.id,
                DEMOGRAPHICS.id,
                {"age_range": "18-24", "gender": "declined", "race_ethnicity": "declined"},
                at,
            )
        elif step.kind == "survey" and PERCEPTION.id in step.instruments:
            rnd = int(step.round or 0)
            r = rounds[rnd]
            about = rated.get(rnd)
            answer = _comparison(rng, r.delta, r.correct_answer)
            kw = {"round": rnd, "trial_id": about}
            study.answers += _answer(
                s, sid, step.id, PERCEPTION.id, {"more_assistance": answer}, at, **kw
            )
            study.answers += _answer(s, sid, step.id, SOA.id, soa_raw[rnd], at, **kw)
    study.participants += 1


def build_synthetic_study(
    engine: Engine,
    participants: int = 24,
    *,
    seed: int = 0,
    incomplete: int = 1,
    interrupt_p: float = 0.02,
) -> SyntheticStudy:
    """Store a synthetic study of ``participants`` in ``engine``'s database (see the module).

    The last ``incomplete`` sessions stop two thirds into the plan;
    ``interrupt_p`` is each trial's chance of an interrupted first attempt.
    """
    rng = np.random.default_rng(seed)
    study = SyntheticStudy()
    with Session(engine) as s, s.begin():
        for i in range(participants):
            plan = draw_plan(1000 + seed * 1000 + i)
            _participant(
                s,
                rng,
                f"S{i + 1:03d}",
                plan,
                T0 + dt.timedelta(days=i),
                complete=i < participants - incomplete,
                interrupt_p=interrupt_p,
                study=study,
            )
    return study
