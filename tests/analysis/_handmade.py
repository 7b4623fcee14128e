"""A small export written by hand (CSV files, as another site's tool might write them).

Three participants. P1 and P2 completed their sessions, P3 did not.

Perception rounds (RQ1), Δ and answer (correct answer in brackets):

    P1 r1  Δ 0.0  equal  [equal]   rated trial α 0    obey 5
    P1 r2  Δ 0.2  second [second]  rated trial α 1    obey 1
    P2 r1  Δ 0.0  first  [equal]   rated trial α 0    obey 4
    P2 r2  Δ 0.2  equal  [second]  rated trial α 0.5  obey 3
    P3 r1  Δ 0.0  equal  [equal]   rated trial α 1    obey 2
    P3 r2  Δ 0.2  first  [second]  rated trial interrupted, never accepted

Every rated round: control 3, intended scored like obey (raw = 6 − obey),
movement = obey. Path length until the grasp and mean θd of the rated trials,
in the order above: 0.6, 0.2, 0.4, 0.5, 0.3 m and 0.1, 0.5, 0.3, 0.2, 0.4 rad
(θd = 0.7 − path).

Preference trials (RQ5, RQ6), accepted: mean α 0.5, 0.5, 1.0, 0.0, 0.55;
std 0, 0, 0, 0, 0.15; changes 0, 0, 1, 1, 2. Left out: one re-run (an earlier
accepted attempt of a step accepted again), one never accepted.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from backend.analysis.load import OPTIONAL_COLUMNS, REQUIRED_COLUMNS

PARTICIPANTS = [
    {"id": 1, "code": "P1"},
    {"id": 2, "code": "P2"},
    {"id": 3, "code": "P3"},
]
SESSIONS = [
    {"id": 11, "participant_id": 1, "status": "completed", "participant_code": "P1"},
    {"id": 12, "participant_id": 2, "status": "completed", "participant_code": "P2"},
    {"id": 13, "participant_id": 3, "status": "active", "participant_code": "P3"},
]
# (session, code, round, delta, alpha_first, alpha_second, answer, correct_answer,
#  rated trial id, obey, path_to_grasp, theta_d)
ROUNDS = [
    (11, "P1", 1, 0.0, 0.0, 0.0, "equal", "equal", 102, 5, 0.6, 0.1),
    (11, "P1", 2, 0.2, 0.8, 1.0, "second", "second", 104, 1, 0.2, 0.5),
    (12, "P2", 1, 0.0, 0.0, 0.0, "first", "equal", 202, 4, 0.4, 0.3),
    (12, "P2", 2, 0.2, 0.3, 0.5, "equal", "second", 204, 3, 0.5, 0.2),
    (13, "P3", 1, 0.0, 1.0, 1.0, "equal", "equal", 302, 2, 0.3, 0.4),
    (13, "P3", 2, 0.2, 0.8, 1.0, "first", "second", None, None, None, None),
]
# (id, session, code, step, attempt, status, success_confirmed, mean, std, changes)
PREFERENCE = [
    (501, 11, "P1", "preference/1", 1, "ok", 1, 0.5, 0.0, 0),
    (502, 11, "P1", "preference/2", 1, "ok", 1, 0.5, 0.0, 0),
    (503, 11, "P1", "preference/3", 1, "ok", 0, 1.0, 0.0, 1),
    (504, 12, "P2", "preference/1", 1, "ok", 1, 0.0, 0.0, 1),
    (505, 12, "P2", "preference/2", 1, "ok", 1, 0.9, 0.2, 1),  # re-run below: left out
    (506, 12, "P2", "preference/2", 2, "ok", 1, 0.55, 0.15, 2),
    (507, 12, "P2", "preference/3", 1, "aborted", None, 0.7, 0.1, 1),  # never accepted
]


def _trial(**kw: Any) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(
        (*REQUIRED_COLUMNS["trials"], *OPTIONAL_COLUMNS["trials"]), ""
    )
    row.update(status="ok", attempt=1, success_confirmed=1, data_collection=0)
    row.update(kw)
    return row


def trials(with_grasp_path: bool = True) -> list[dict[str, Any]]:
    """trials.csv's rows (perception pairs and preference trials)."""
    out = []
    for sid, code, rnd, _delta, a1, a2, _ans, _right, rated, _obey, path, theta in ROUNDS:
        base = {"session_id": sid, "participant_code": code, "phase": "perception"}
        first = (sid - 10) * 100 + rnd * 2 - 1  # session 11: 101, 103, ...
        out.append(
            _trial(
                id=first,
                step=f"perception/round-{rnd}/trial-1",
                alpha_mode="fixed",
                alpha_initial=a1,
                alpha_mean=a1,
                alpha_std=0.0,
                alpha_changes=0,
                **base,
            )
        )
        second: dict[str, Any] = {
            "step": f"perception/round-{rnd}/trial-2",
            "alpha_mode": "fixed",
            "alpha_initial": a2,
            "alpha_mean": a2,
            "alpha_std": 0.0,
            "alpha_changes": 0,
            **base,
        }
        if rated is None:
            out.append(_trial(id=first + 1, status="interrupted", success_confirmed="", **second))
        else:
            out.append(
                _trial(
                    id=rated,
                    path_length_m=path + 0.13,
                    path_length_to_grasp_m=path,
                    theta_d_mean_rad=theta,
                    **second,
                )
            )
    for tid, sid, code, step, attempt, status, confirmed, mean, std, changes in PREFERENCE:
        out.append(
            _trial(
                id=tid,
                session_id=sid,
                participant_code=code,
                phase="preference",
                step=step,
                attempt=attempt,
                status=status,
                success_confirmed="" if confirmed is None else confirmed,
                data_collection=1,
                alpha_mode="dial",
                alpha_initial=0.5,
                alpha_mean=mean,
                alpha_std=std,
                alpha_changes=changes,
            )
        )
    if not with_grasp_path:
        for row in out:
            del row["path_length_to_grasp_m"]
    return sorted(out, key=lambda r: int(r["id"]))


def survey_responses() -> list[dict[str, Any]]:
    out = []
    for sid, code, rnd, _d, _a1, _a2, _answer, _right, rated, obey, _path, _theta in ROUNDS:
        base = {"session_id": sid, "round": rnd, "participant_code": code}
        base["trial_id"] = "" if rated is None else rated
        out.append({**base, "instrument": "perception", "item": "more_assistance", "score": ""})
        if obey is None:
            continue
        for item, value in (("obey", obey), ("control", 3), ("intended", obey), ("movement", obey)):
            out.append({**base, "instrument": "soa", "item": item, "score": float(value)})
    return out


def perception() -> list[dict[str, Any]]:
    out = []
    for sid, code, rnd, delta, a1, a2, answer, right, rated, *_ in ROUNDS:
        first = (sid - 10) * 100 + rnd * 2 - 1
        out.append(
            {
                "session_id": sid,
                "participant_code": code,
                "round": rnd,
                "alpha_first": a1,
                "alpha_second": a2,
                "delta": delta,
                "trial_first_id": first,
                "trial_second_id": "" if rated is None else rated,
                "answer": answer,
                "correct_answer": right,
                "correct": int(answer == right),
            }
        )
    return out


def write_csv(path: Path, rows: list[dict[str, Any]], header: tuple[str, ...] | None = None):
    cols = list(header or rows[0].keys())
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def write_export(
    folder: Path, *, version: int | str = 1, with_grasp_path: bool = True, drop: str = ""
) -> Path:
    """The hand-made export in ``folder`` (CSV). ``drop``: "file" or "file.column" to leave out."""
    folder.mkdir(parents=True, exist_ok=True)
    tables = {
        "participants": PARTICIPANTS,
        "sessions": SESSIONS,
        "trials": trials(with_grasp_path),
        "survey_responses": survey_responses(),
        "perception": perception(),
    }
    codebook = [
        {"file": f"{name}.csv", "column": c, "codebook_version": version}
        for name, rows in tables.items()
        for c in rows[0]
    ]
    tables["codebook"] = codebook
    for name, rows in tables.items():
        if drop == name:
            continue
        column = drop.split(".", 1)[1] if drop.startswith(f"{name}.") else None
        write_csv(
            folder / f"{name}.csv", [{k: v for k, v in r.items() if k != column} for r in rows]
        )
    return folder
