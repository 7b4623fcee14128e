"""The study export: participants, sessions, trials, survey responses, perception, events.

A small study is built directly in the database (two participants, one with a
session through three perception rounds, an interrupted trial and its
accepted re-run, demographics with a declined item, two answered rounds),
exported, and every file is checked row by row on SQLite and PostgreSQL.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import logging
from dataclasses import dataclass, field
from typing import Any

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from backend.export.codebook import CODEBOOK, FILE_COLUMNS
from backend.export.csv import export_study
from backend.storage.models import (
    EVENT_COLUMNS,
    SESSION_COLUMNS,
    SURVEY_RESPONSE_COLUMNS,
    TRIAL_COLUMNS,
    Event,
    Participant,
    StudySession,
    SurveyResponse,
    Trial,
)
from backend.storage.writer import SampleWriter
from backend.study.instruments import DEMOGRAPHICS, INSTRUMENTS, PERCEPTION, SOA, score
from backend.study.plan import GENERATOR, PLAN_VERSION, Plan, draw_plan
from tests.storage._helpers import make_sample

T0 = dt.datetime(2026, 12, 14, 9, 0, tzinfo=dt.UTC)
NOTES = "NOTE-7f3a: came late, mentioned their sister works here"
TOKEN_SHA256 = "c0ffee" + "5e" * 29
OLD_TRIAL_COLUMNS = (
    "id",
    "task",
    "goal",
    "alpha_mode",
    "alpha_initial",
    "control_rate_hz",
    "robot",
    "settings",
    "session_id",
    "phase",
    "step",
    "started_at",
    "ended_at",
    "status",
    "grasp_success",
    "duration_s",
    "path_length_m",
    "alpha_mean",
    "alpha_std",
    "alpha_changes",
    "theta_d_mean_rad",
    "samples_count",
)


def _read(path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _header(path) -> list[str]:
    with open(path, newline="", encoding="utf-8") as f:
        return next(csv.reader(f))


def _at(minutes: float) -> dt.datetime:
    return T0 + dt.timedelta(minutes=minutes)


def _z(t: dt.datetime) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _wrong(answer: str) -> str:
    return next(a for a in ("first", "second", "equal") if a != answer)


@dataclass
class Study:
    """What was stored, for the checks."""

    plan: Plan
    participant_ids: dict[str, int] = field(default_factory=dict)
    session_ids: dict[str, int] = field(default_factory=dict)
    trials: dict[str, int] = field(default_factory=dict)
    answers: dict[int, str] = field(default_factory=dict)
    samples: int = 0


def _trial(s: Session, session_id: int | None, plan: Plan | None, step_id: str | None, **kw):
    fields: dict[str, Any] = {
        "task": "cylinder",
        "goal": "near",
        "alpha_mode": "dial",
        "alpha_initial": 0.5,
        "control_rate_hz": 500.0,
        "robot": "twin",
        "settings": {"v_max_mps": 0.1},
        "session_id": session_id,
        "started_at": _at(10),
        "status": "ok",
    }
    if plan is not None and step_id is not None:
        step = plan.step(step_id)
        fields.update(
            task=step.task,
            goal=step.goal,
            alpha_mode=step.alpha_mode,
            alpha_initial=step.alpha,
            phase=step.phase,
            step=step.id,
            round=step.round,
            pair_position=step.pair_position,
            delta=step.delta,
            alpha_shown=step.show_alpha,
            data_collection=step.data_collection,
        )
    fields.update(kw)
    trial = Trial(**fields)
    s.add(trial)
    s.flush()
    return trial.id


def _answer(s: Session, session_id: int, step: str, instrument: str, answers: dict[str, str], **kw):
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
                answered_at=_at(30 + position),
                **kw,
            )
        )


def build_study(engine: Engine) -> Study:
    """P001: a session through three perception rounds; P002: a session with nothing done."""
    plan = draw_plan(20261214)
    study = Study(plan=plan)
    rounds = {r.round: r for r in plan.perception_rounds}
    with Session(engine) as s, s.begin():
        for code, seed in (("P001", plan.seed), ("P002", 7)):
            p = Participant(
                code=code,
                seed=seed,
                plan_generator=GENERATOR,
                plan_version=PLAN_VERSION,
                plan=draw_plan(seed).to_json_dict(),
                notes=NOTES,
                created_at=_at(0),
            )
            s.add(p)
            s.flush()
            study.participant_ids[code] = p.id
            sess = StudySession(
                participant_id=p.id,
                status="active",
                step_index=3,
                stage="ready",
                attempt=1,
                paused=False,
                unblinded=code == "P001",
                revision=12,
                tablet_token_sha256=TOKEN_SHA256,
                tablet_paired_at=_at(1),
                started_at=_at(1),
                updated_at=_at(50),
            )
            s.add(sess)
            s.flush()
            study.session_ids[code] = sess.id
        sid = study.session_ids["P001"]
        tr = study.trials
        tr["by_hand"] = _trial(s, None, None, None)
        tr["assist"] = _trial(
            s, sid, plan, "assist_training/cylinder-near", attempt=1, success_confirmed=True
        )
        # Round 1: the first trial is interrupted (not accepted) and re-run.
        tr["r1t1_interrupted"] = _trial(
            s,
            sid,
            plan,
            "perception/round-1/trial-1",
            attempt=1,
            status="interrupted",
            success_confirmed=None,
        )
        tr["r1t1_rerun"] = _trial(
            s, sid, plan, "perception/round-1/trial-1", attempt=2, success_confirmed=True
        )
        tr["r1t2"] = _trial(
            s,
            sid,
            plan,
            "perception/round-1/trial-2",
            attempt=1,
            grasp_success=True,
            success_confirmed=False,  # a correction: accepted, as a failure
        )
        # Round 2: the second trial accepted twice (a repeat): the newest attempt counts.
        tr["r2t1"] = _trial(
            s, sid, plan, "perception/round-2/trial-1", attempt=1, success_confirmed=True
        )
        tr["r2t2_a1"] = _trial(
            s, sid, plan, "perception/round-2/trial-2", attempt=1, success_confirmed=True
        )
        tr["r2t2_a2"] = _trial(
            s, sid, plan, "perception/round-2/trial-2", attempt=2, success_confirmed=True
        )
        # Round 3: the second trial is still running, nothing answered.
        tr["r3t1"] = _trial(
            s, sid, plan, "perception/round-3/trial-1", attempt=1, success_confirmed=True
        )
        tr["r3t2_running"] = _trial(
            s, sid, plan, "perception/round-3/trial-2", attempt=1, status="running"
        )
        _answer(
            s,
            sid,
            "demographics/survey",
            "demographics",
            {"age_range": "25-30", "gender": "declined", "race_ethnicity": "white"},
        )
        study.answers = {1: rounds[1].correct_answer, 2: _wrong(rounds[2].correct_answer)}
        for rnd, about in ((1, tr["r1t2"]), (2, tr["r2t2_a2"])):
            step = f"perception/round-{rnd}/survey"
            _answer(
                s,
                sid,
                step,
                "perception",
                {"more_assistance": study.answers[rnd]},
                round=rnd,
                trial_id=about,
            )
            _answer(
                s,
                sid,
                step,
                "soa",
                {"obey": "5", "control": "4", "intended": "4", "movement": "1"},
                round=rnd,
                trial_id=about,
            )
        s.add(Event(session_id=sid, at=_at(2), kind="session_start", detail={}))
        s.add(
            Event(
                session_id=sid,
                trial_id=tr["r1t1_interrupted"],
                at=_at(20),
                kind="deviation",
                detail={"action": "rerun", "reason": "e-stop pressed by accident"},
            )
        )
        s.add(Event(at=_at(21), kind="lease_change", detail={"to": "tab"}))
    with SampleWriter(engine) as writer:
        rec = writer.recorder_for(study.trials["r1t1_rerun"])
        for i in range(7):
            rec.append(make_sample(i))
        study.samples = 7
    return study


@pytest.fixture
def exported(engine, tmp_path):
    """The study, exported: (study, result, out_dir)."""
    study = build_study(engine)
    out = tmp_path / "out"
    result = export_study(engine, out)
    return study, result, out


def test_every_file_is_written_with_its_header_and_a_codebook_entry_per_column(exported):
    _, result, out = exported
    assert list(result.rows) == list(FILE_COLUMNS)
    assert sorted(p.name for p in out.iterdir()) == sorted(FILE_COLUMNS)
    codebook = _read(out / "codebook.csv")
    for name in FILE_COLUMNS:
        header = _header(out / name)
        assert tuple(header) == FILE_COLUMNS[name], name
        described = [r["column"] for r in codebook if r["file"] == name]
        assert described == header, f"{name}: codebook must cover exactly the header, in order"
        assert len(_read(out / name)) == result.rows[name], name
    assert {r["file"] for r in codebook} == set(FILE_COLUMNS)
    assert len(codebook) == len(CODEBOOK) == sum(len(c) for c in FILE_COLUMNS.values())
    assert all(r["type"] and r["meaning"] for r in codebook)
    assert {r["type"] for r in codebook} <= {
        "integer",
        "float",
        "boolean",
        "string",
        "timestamp",
        "json",
    }
    meaning = {(r["file"], r["column"]): r["meaning"] for r in codebook}
    assert "alpha condition" in meaning[("trials.csv", "alpha_mode")]
    assert "alpha condition" in meaning[("trials.csv", "alpha_initial")]


def test_no_notes_no_token_hash_no_plan_in_any_file(exported):
    _, _, out = exported
    for name in FILE_COLUMNS:
        text = (out / name).read_text(encoding="utf-8")
        assert "NOTE-7f3a" not in text and "sister" not in text, name
        assert TOKEN_SHA256 not in text, name
        header = _header(out / name)
        assert not {"notes", "tablet_token_sha256", "plan"} & set(header), name
    assert "tablet_token_sha256" in SESSION_COLUMNS  # it exists, and is left out


def test_participants_have_their_demographics_raw_with_declined_kept(exported):
    study, _, out = exported
    rows = _read(out / "participants.csv")
    assert [r["code"] for r in rows] == ["P001", "P002"]
    p1, p2 = rows
    assert p1 == {
        "id": str(study.participant_ids["P001"]),
        "code": "P001",
        "seed": str(study.plan.seed),
        "plan_generator": GENERATOR,
        "plan_version": str(PLAN_VERSION),
        "created_at": _z(_at(0)),
        "age_range": "25-30",
        "gender": "declined",
        "race_ethnicity": "white",
        "demographics_instrument_hash": DEMOGRAPHICS.hash,
    }
    assert p2["seed"] == "7"
    assert [p2[c] for c in ("age_range", "gender", "race_ethnicity")] == ["", "", ""]
    assert p2["demographics_instrument_hash"] == ""


def test_sessions_carry_the_participant_code_and_every_column_but_the_token(exported):
    study, _, out = exported
    rows = _read(out / "sessions.csv")
    assert _header(out / "sessions.csv") == [
        *(c for c in SESSION_COLUMNS if c != "tablet_token_sha256"),
        "participant_code",
    ]
    by_code = {r["participant_code"]: r for r in rows}
    s1 = by_code["P001"]
    assert s1["id"] == str(study.session_ids["P001"])
    assert s1["participant_id"] == str(study.participant_ids["P001"])
    assert (s1["status"], s1["stage"], s1["step_index"], s1["revision"]) == (
        "active",
        "ready",
        "3",
        "12",
    )
    assert (s1["paused"], s1["unblinded"], by_code["P002"]["unblinded"]) == ("0", "1", "0")
    assert s1["tablet_paired_at"] == _z(_at(1)) and s1["ended_at"] == ""
    assert s1["trial_id"] == "" and s1["proposed_success"] == ""


def test_trials_keep_the_old_columns_first_and_add_the_study_ones(exported):
    study, _, out = exported
    header = _header(out / "trials.csv")
    new = [c for c in TRIAL_COLUMNS if c not in OLD_TRIAL_COLUMNS]
    assert header == [*OLD_TRIAL_COLUMNS, *new, "participant_code"]
    assert set(new) == {
        "round",
        "pair_position",
        "delta",
        "alpha_shown",
        "data_collection",
        "attempt",
        "success_confirmed",
        # the measures of migration 0004
        "alpha_start",
        "alpha_min",
        "alpha_max",
        "alpha_final",
        "alpha_perceptible_change",
        "path_length_to_grasp_m",
        "grasp_success_first_close",
        # the assistance options of migration 0006
        "alpha_cap",
        "theta_max_rad",
        "goal_source",
        "goal_candidates",
        "goal_threshold",
    }
    rows = {int(r["id"]): r for r in _read(out / "trials.csv")}
    assert list(rows) == sorted(rows) and len(rows) == len(study.trials)
    tr = study.trials
    hand = rows[tr["by_hand"]]
    assert (hand["session_id"], hand["participant_code"], hand["round"]) == ("", "", "")
    assert hand["success_confirmed"] == "" and hand["phase"] == ""
    r1 = next(r for r in study.plan.perception_rounds if r.round == 1)
    inter, rerun = rows[tr["r1t1_interrupted"]], rows[tr["r1t1_rerun"]]
    assert inter["status"] == "interrupted" and inter["success_confirmed"] == ""
    assert rerun["success_confirmed"] == "1" and rerun["attempt"] == "2"
    assert rerun["participant_code"] == "P001"
    assert rerun["session_id"] == str(study.session_ids["P001"])
    assert (rerun["phase"], rerun["step"]) == ("perception", "perception/round-1/trial-1")
    assert (rerun["round"], rerun["pair_position"]) == ("1", "1")
    assert float(rerun["delta"]) == r1.delta
    assert (rerun["alpha_mode"], float(rerun["alpha_initial"])) == ("fixed", r1.alpha_first)
    assert (rerun["alpha_shown"], rerun["data_collection"]) == ("0", "0")
    second = rows[tr["r1t2"]]
    assert second["pair_position"] == "2" and float(second["alpha_initial"]) == r1.alpha_second
    assert (second["grasp_success"], second["success_confirmed"]) == ("1", "0")
    assist = rows[tr["assist"]]
    assert (assist["alpha_mode"], assist["alpha_shown"], assist["round"]) == ("dial", "1", "")
    assert json.loads(assist["settings"]) == {"v_max_mps": 0.1}


def test_survey_responses_are_long_raw_and_scored(exported):
    study, _, out = exported
    header = _header(out / "survey_responses.csv")
    assert header == [*SURVEY_RESPONSE_COLUMNS, "participant_code"]
    rows = _read(out / "survey_responses.csv")
    assert len(rows) == 3 + 2 * (1 + 4)
    assert all(r["participant_code"] == "P001" for r in rows)
    assert all(r["session_id"] == str(study.session_ids["P001"]) for r in rows)
    demo = [r for r in rows if r["instrument"] == "demographics"]
    assert [(r["item"], r["item_position"], r["raw"], r["score"]) for r in demo] == [
        ("age_range", "1", "25-30", ""),
        ("gender", "2", "declined", ""),
        ("race_ethnicity", "3", "white", ""),
    ]
    assert all(
        r["instrument_hash"] == DEMOGRAPHICS.hash and r["round"] == r["trial_id"] == ""
        for r in demo
    )
    soa = {(int(r["round"]), r["item"]): r for r in rows if r["instrument"] == "soa"}
    assert soa[(1, "intended")]["raw"] == "4" and float(soa[(1, "intended")]["score"]) == 2.0
    assert float(soa[(2, "obey")]["score"]) == 5.0 and soa[(2, "movement")]["item_position"] == "4"
    assert soa[(2, "obey")]["trial_id"] == str(study.trials["r2t2_a2"])
    assert all(r["instrument_hash"] == SOA.hash for r in soa.values())
    perc = [r for r in rows if r["instrument"] == "perception"]
    assert [(r["round"], r["raw"], r["score"]) for r in perc] == [
        ("1", study.answers[1], ""),
        ("2", study.answers[2], ""),
    ]
    assert all(r["instrument_hash"] == PERCEPTION.hash for r in perc)
    assert rows[0]["answered_at"].endswith("Z")


def test_perception_has_one_row_per_round_with_the_accepted_trials_and_correctness(exported):
    study, _, out = exported
    rows = _read(out / "perception.csv")
    s1, s2 = study.session_ids["P001"], study.session_ids["P002"]
    assert [(int(r["session_id"]), int(r["round"])) for r in rows] == [
        *((s1, n) for n in range(1, 6)),
        *((s2, n) for n in range(1, 6)),
    ]
    rounds = {r.round: r for r in study.plan.perception_rounds}
    mine = {int(r["round"]): r for r in rows if int(r["session_id"]) == s1}
    for n, row in mine.items():
        want = rounds[n]
        assert row["participant_code"] == "P001"
        assert float(row["alpha_first"]) == want.alpha_first
        assert float(row["alpha_second"]) == want.alpha_second
        assert float(row["delta"]) == want.delta
        assert row["correct_answer"] == want.correct_answer
    tr = study.trials
    assert (mine[1]["trial_first_id"], mine[1]["trial_second_id"]) == (
        str(tr["r1t1_rerun"]),
        str(tr["r1t2"]),
    )
    assert (mine[1]["answer"], mine[1]["correct"]) == (rounds[1].correct_answer, "1")
    assert (mine[2]["trial_first_id"], mine[2]["trial_second_id"]) == (
        str(tr["r2t1"]),
        str(tr["r2t2_a2"]),
    )
    assert mine[2]["answer"] == study.answers[2] != rounds[2].correct_answer
    assert mine[2]["correct"] == "0"
    assert (mine[3]["trial_first_id"], mine[3]["trial_second_id"]) == (str(tr["r3t1"]), "")
    assert mine[3]["answer"] == mine[3]["correct"] == ""
    for n in (4, 5):
        assert mine[n]["trial_first_id"] == mine[n]["trial_second_id"] == mine[n]["answer"] == ""
    other_plan = {r.round: r for r in draw_plan(7).perception_rounds}
    theirs = [r for r in rows if int(r["session_id"]) == s2]
    assert all(r["participant_code"] == "P002" for r in theirs)
    assert [float(r["alpha_first"]) for r in theirs] == [
        other_plan[n].alpha_first for n in range(1, 6)
    ]
    assert all(
        r["trial_first_id"] == r["trial_second_id"] == r["answer"] == r["correct"] == ""
        for r in theirs
    )


def test_events_include_the_session_and_its_deviations(exported):
    study, result, out = exported
    assert _header(out / "events.csv") == list(EVENT_COLUMNS)
    assert "session_id" in EVENT_COLUMNS
    rows = _read(out / "events.csv")
    assert [r["kind"] for r in rows] == ["session_start", "deviation", "lease_change"]
    sid = str(study.session_ids["P001"])
    start, deviation, lease = rows
    assert (start["session_id"], start["trial_id"]) == (sid, "")
    assert deviation["session_id"] == sid
    assert deviation["trial_id"] == str(study.trials["r1t1_interrupted"])
    assert json.loads(deviation["detail"])["reason"] == "e-stop pressed by accident"
    assert lease["session_id"] == ""
    assert result.rows["samples.csv"] == study.samples
    samples = _read(out / "samples.csv")
    assert {r["trial_id"] for r in samples} == {str(study.trials["r1t1_rerun"])}


def test_export_of_chosen_trials_keeps_their_sessions_only(engine, tmp_path):
    study = build_study(engine)
    hand = export_study(engine, tmp_path / "hand", trial_ids=[study.trials["by_hand"]])
    assert hand.rows["trials.csv"] == 1
    for name in ("participants.csv", "sessions.csv", "survey_responses.csv", "perception.csv"):
        assert hand.rows[name] == 0, name
    one = export_study(engine, tmp_path / "one", trial_ids=[study.trials["r1t1_rerun"]])
    assert one.rows["trials.csv"] == 1 and one.rows["samples.csv"] == study.samples
    assert [r["code"] for r in _read(tmp_path / "one" / "participants.csv")] == ["P001"]
    assert [r["participant_code"] for r in _read(tmp_path / "one" / "sessions.csv")] == ["P001"]
    assert one.rows["survey_responses.csv"] == 13 and one.rows["perception.csv"] == 5
    # Only the trial's own events: the session's other events have no or another trial.
    assert one.rows["events.csv"] == 0
    none = export_study(engine, tmp_path / "none", trial_ids=[])
    assert all(n == 0 for name, n in none.rows.items() if name != "codebook.csv")


def test_a_stored_plan_that_cannot_be_read_leaves_its_session_out_of_perception(
    engine, tmp_path, caplog
):
    study = build_study(engine)
    with Session(engine) as s, s.begin():
        p = s.get(Participant, study.participant_ids["P002"])
        assert p is not None
        p.plan = {"not": "a plan"}
    with caplog.at_level(logging.WARNING, logger="backend.export.csv"):
        result = export_study(engine, tmp_path)
    assert result.rows["perception.csv"] == 5
    assert {r["participant_code"] for r in _read(tmp_path / "perception.csv")} == {"P001"}
    assert f"session {study.session_ids['P002']} left out" in caplog.text
    assert result.rows["participants.csv"] == 2 and result.rows["sessions.csv"] == 2
