"""A real rehearsal session, exported and read back: every value is what the codebook says.

The session runs on the twin with the scripted participant (``test_study_service``'s
rig: a real database, real trials at rehearsal speed): the demographics survey, the
first perception round's two trials and its survey. Then ``export_study`` writes the
files and each one is read back: every header column has a codebook row, every value
parses as the codebook's type, and a categorical column holds only its vocabulary.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import math
from pathlib import Path

from backend.export.codebook import FILE_COLUMNS
from backend.export.csv import export_study, read_codebook
from backend.vocabulary import EventKind, GraspPhase
from tests.study.test_study_service import (  # noqa: F401 - open_rig is a fixture
    enrol_and_start,
    jump,
    open_rig,
    run_to_review,
    submit_screen,
)


def _parses_as(type_: str, value: str) -> bool:  # noqa: PLR0911
    """Whether a non-empty CSV field is a value of the codebook's ``type_``."""
    try:
        if type_ == "integer":
            return str(int(value)) == value
        if type_ == "float":
            return math.isfinite(float(value))
        if type_ == "boolean":
            return value in ("0", "1")
        if type_ == "timestamp":
            return value.endswith("Z") and dt.datetime.fromisoformat(value[:-1]) is not None
        if type_ == "json":
            json.loads(value)
            return True
        return type_ == "string"
    except ValueError:
        return False


def _read(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def test_every_value_of_a_rehearsal_export_is_in_the_codebook(open_rig, tmp_path):  # noqa: F811
    rig = open_rig()
    study = rig.study
    sid = enrol_and_start(study)
    jump(study, sid, "demographics/survey")
    pairing = study.pair_tablet(sid, "http://panel.test")
    submit_screen(study, sid, pairing.token)
    jump(study, sid, "perception/round-1/trial-1")
    trial_ids = []
    for _ in range(2):
        view = run_to_review(rig, sid)
        trial_ids.append(int(view["trial_id"]))
        study.act(sid, "confirm", success=bool(view["proposed_success"]))
    pairing = study.pair_tablet(sid, "http://panel.test")
    submit_screen(study, sid, pairing.token)  # perception
    submit_screen(study, sid, pairing.token)  # soa
    rig.stop()  # every sample and event committed

    out = tmp_path / "export"
    export_study(rig.store.engine, out)
    codebook = read_codebook(out / "codebook.csv")
    by_file: dict[str, dict[str, dict[str, str]]] = {}
    for entry in codebook:
        by_file.setdefault(entry["file"], {})[entry["column"]] = entry
    assert list(by_file) == list(FILE_COLUMNS)

    seen: dict[tuple[str, str], set[str]] = {}
    for name, entries in by_file.items():
        header, rows = _read(out / name)
        assert header == list(entries), f"{name}: header and codebook differ"
        assert rows, f"{name} is empty: the session should have filled it"
        for row in rows:
            for column, value in row.items():
                if value == "":
                    continue  # NULL
                entry = entries[column]
                assert _parses_as(entry["type"], value), (name, column, entry["type"], value)
                if entry["values"]:
                    assert value in entry["values"].split("|"), (name, column, value)
                    seen.setdefault((name, column), set()).add(value)

    # The export did hold the vocabularies the loop and the runner write.
    kinds = seen[("events.csv", "kind")]
    assert {EventKind.TRIAL_START, EventKind.GRASP_PHASE, EventKind.GRASP_RESULT} <= kinds
    assert {EventKind.STEP_ACTION, EventKind.SURVEY_SAVED, EventKind.TABLET_PAIRED} <= kinds
    assert {GraspPhase.IDLE, GraspPhase.APPROACH, GraspPhase.LIFT} <= seen[
        ("samples.csv", "grasp_phase")
    ]
    assert seen[("trials.csv", "phase")] == {"perception"}
    assert seen[("perception.csv", "answer")] <= {"first", "second", "equal"}
    # And the new measures of the trials that ran.
    _, trials = _read(out / "trials.csv")
    for row in (r for r in trials if int(r["id"]) in trial_ids):
        assert row["status"] == "ok"
        for column in (
            "alpha_start",
            "alpha_min",
            "alpha_max",
            "alpha_final",
            "alpha_perceptible_change",
            "path_length_to_grasp_m",
            "grasp_success_first_close",
        ):
            assert row[column] != "", column
        assert float(row["path_length_to_grasp_m"]) < float(row["path_length_m"])
        assert float(row["alpha_std"]) == 0.0  # a fixed alpha: exactly 0
        assert float(row["alpha_mean"]) == float(row["alpha_start"])
