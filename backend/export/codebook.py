"""The export's codebook: every column of every file, generated from the models and vocabularies.

Each entry comes from a model column's ``info`` (``backend.storage.models``), the
vocabularies (``backend.vocabulary``) and the instruments; only the columns the export
derives (participant codes, demographics, perception rounds) are described here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Final

from sqlalchemy import JSON, Boolean, Column, Double, Integer, String

from backend.storage.models import (
    EVENT_COLUMNS,
    SAMPLE_COLUMNS,
    SESSION_COLUMNS,
    SURVEY_RESPONSE_COLUMNS,
    TRIAL_COLUMNS,
    Event,
    Participant,
    SampleRow,
    StudySession,
    SurveyResponse,
    Trial,
    UTCDateTime,
)
from backend.study.instruments import DEMOGRAPHICS, INSTRUMENTS
from backend.vocabulary import PerceptionAnswer

#: Version of the exported files' columns and their meanings, written in every row of
#: codebook.csv (``codebook_version``). Raise it whenever a column is added, removed or
#: changes meaning: ``backend.analysis`` refuses an export whose version it does not know.
CODEBOOK_VERSION: Final = 1

_CONVENTIONS: Final = (
    "Floats are the shortest decimal that reads back to the identical double. "
    "An empty field is NULL (for floats: not finite). Booleans are 1/0. Times of day "
    "are ISO 8601 UTC (…Z). Strings may be quoted."
)


@dataclass(frozen=True)
class CodebookEntry:
    """One column of one exported file.

    ``values`` lists every value a categorical column may hold (its vocabulary);
    empty for the others.
    """

    file: str
    column: str
    type: str
    unit: str
    meaning: str
    values: tuple[str, ...] = ()


def _e(
    file: str, column: str, type_: str, unit: str, meaning: str, values: Iterable[str] = ()
) -> CodebookEntry:
    return CodebookEntry(file, column, type_, unit, meaning, tuple(str(v) for v in values))


def _column_type(col: Column[Any]) -> str:
    """The codebook's type of a model column (from its SQL type)."""
    t = col.type
    if isinstance(t, UTCDateTime):
        return "timestamp"
    if isinstance(t, JSON):
        return "json"
    if isinstance(t, Boolean):
        return "boolean"
    if isinstance(t, Integer):  # BigInteger too
        return "integer"
    if isinstance(t, Double):
        return "float"
    if isinstance(t, String):  # Text too
        return "string"
    raise TypeError(f"no codebook type for column {col.name} of type {t}")  # pragma: no cover


def _from_model(file: str, model: type[Any], column: str) -> CodebookEntry:
    """A file's column exported as the model's column is: the model's ``info`` says what it is."""
    col = model.__table__.c[column]
    info = col.info
    if "doc" not in info:  # pragma: no cover - a programming error, caught by the tests
        raise AssertionError(f"{model.__name__}.{column} has no info doc for the codebook")
    vocabulary = info.get("values")
    return _e(file, column, _column_type(col), info.get("unit", ""), info["doc"], vocabulary or ())


#: Columns of ``sessions`` never exported (the tablet's token, even hashed, is a credential).
_SESSION_SECRET_COLUMNS: Final = frozenset({"tablet_token_sha256"})
#: The demographics items, one participants.csv column each (the instrument's item ids).
DEMOGRAPHIC_ITEMS: Final[tuple[str, ...]] = tuple(i.id for i in DEMOGRAPHICS.items)

#: The header of each exported file, in the order the files are written.
FILE_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "participants.csv": (
        "id",
        "code",
        "seed",
        "plan_generator",
        "plan_version",
        "created_at",
        *DEMOGRAPHIC_ITEMS,
        "demographics_instrument_hash",
    ),
    "sessions.csv": (
        *(c for c in SESSION_COLUMNS if c not in _SESSION_SECRET_COLUMNS),
        "participant_code",
    ),
    "trials.csv": (
        *TRIAL_COLUMNS,
        "participant_code",
    ),
    "survey_responses.csv": (*SURVEY_RESPONSE_COLUMNS, "participant_code"),
    "perception.csv": (
        "session_id",
        "participant_code",
        "round",
        "alpha_first",
        "alpha_second",
        "delta",
        "trial_first_id",
        "trial_second_id",
        "answer",
        "correct_answer",
        "correct",
    ),
    "events.csv": EVENT_COLUMNS,
    "samples.csv": SAMPLE_COLUMNS,
    "codebook.csv": (
        "file",
        "column",
        "type",
        "unit",
        "meaning",
        "values",
        "codebook_version",
    ),
}

_CODE_MEANING: Final = "participant's pseudonymous code (participants.csv code)"


def _participant_codebook() -> list[CodebookEntry]:
    f = "participants.csv"
    out = [_from_model(f, Participant, c) for c in FILE_COLUMNS[f][:6]]
    for item in DEMOGRAPHICS.items:
        out.append(
            _e(
                f,
                item.id,
                "string",
                "",
                f"demographics answer to “{item.text}” (declined = prefer not to say); "
                "empty = not answered. From the participant's newest session with "
                "demographics answers",
                item.values,
            )
        )
    out.append(
        _e(
            f,
            "demographics_instrument_hash",
            "string",
            "",
            "hash of the demographics wording answered (survey_responses.csv "
            "instrument_hash); empty = not answered",
        )
    )
    return out


def _session_codebook() -> list[CodebookEntry]:
    f = "sessions.csv"
    return [
        *(_from_model(f, StudySession, c) for c in FILE_COLUMNS[f][:-1]),
        _e(f, "participant_code", "string", "", _CODE_MEANING),
    ]


def _trial_codebook() -> list[CodebookEntry]:
    f = "trials.csv"
    return [
        *(_from_model(f, Trial, c) for c in FILE_COLUMNS[f][:-1]),
        _e(f, "participant_code", "string", "", _CODE_MEANING + "; empty outside a session"),
    ]


#: Survey columns whose vocabulary is the study's instruments (not a StrEnum: the
#: instruments are the one definition of their ids and options).
_SURVEY_VALUES: Final[dict[str, tuple[str, ...]]] = {
    "instrument": tuple(INSTRUMENTS),
    "item": tuple(dict.fromkeys(it.id for i in INSTRUMENTS.values() for it in i.items)),
    "raw": tuple(
        dict.fromkeys(v for i in INSTRUMENTS.values() for it in i.items for v in it.values)
    ),
}


def _survey_codebook() -> list[CodebookEntry]:
    f = "survey_responses.csv"
    out = []
    for c in FILE_COLUMNS[f][:-1]:
        e = _from_model(f, SurveyResponse, c)
        if c in _SURVEY_VALUES:
            e = dataclasses.replace(e, values=_SURVEY_VALUES[c])
        out.append(e)
    return [*out, _e(f, "participant_code", "string", "", _CODE_MEANING)]


def _perception_codebook() -> list[CodebookEntry]:
    f = "perception.csv"
    accepted = (
        "trial the experimenter accepted for the step (success_confirmed set; the newest "
        "attempt if several); empty = none yet"
    )
    return [
        _e(f, "session_id", "integer", "", "session (sessions.csv id)"),
        _e(f, "participant_code", "string", "", _CODE_MEANING),
        _e(f, "round", "integer", "", "perception test round, 1-5, in plan order"),
        _e(f, "alpha_first", "float", "1", "alpha of the round's first trial (the plan's)"),
        _e(f, "alpha_second", "float", "1", "alpha of the round's second trial (the plan's)"),
        _e(f, "delta", "float", "1", "Δ = |alpha_first − alpha_second|"),
        _e(f, "trial_first_id", "integer", "", "first trial of the round: " + accepted),
        _e(f, "trial_second_id", "integer", "", "second trial of the round: " + accepted),
        _e(
            f,
            "answer",
            "string",
            "",
            "“Which trial had more assistance?” (survey_responses.csv raw of "
            "perception more_assistance); empty = not answered",
            PerceptionAnswer,
        ),
        _e(
            f,
            "correct_answer",
            "string",
            "",
            "the trial with the higher alpha (equal when Δ = 0)",
            PerceptionAnswer,
        ),
        _e(
            f,
            "correct",
            "boolean",
            "",
            "answer is correct_answer (1) or not (0); empty = not answered",
        ),
    ]


def _event_codebook() -> list[CodebookEntry]:
    f = "events.csv"
    return [_from_model(f, Event, c) for c in FILE_COLUMNS[f]]


def _sample_codebook() -> list[CodebookEntry]:
    f = "samples.csv"
    return [_from_model(f, SampleRow, c) for c in FILE_COLUMNS[f]]


def _codebook_codebook() -> list[CodebookEntry]:
    f = "codebook.csv"
    return [
        _e(f, "file", "string", "", "exported file the column belongs to"),
        _e(f, "column", "string", "", "column name (the file's header)"),
        _e(f, "type", "string", "", "integer, float, boolean, string, timestamp or json"),
        _e(f, "unit", "string", "", "unit of the values (1 = dimensionless; empty = none)"),
        _e(f, "meaning", "string", "", "what the column holds. " + _CONVENTIONS),
        _e(
            f,
            "values",
            "string",
            "",
            "every value a categorical column may hold, separated by |; empty for "
            "the other columns",
        ),
        _e(
            f,
            "codebook_version",
            "integer",
            "",
            "version of the export's columns and meanings (the same in every row); it "
            "changes whenever a column is added, removed or changes meaning",
        ),
    ]


_CODEBOOK_PARTS: Final[dict[str, Callable[[], list[CodebookEntry]]]] = {
    "participants.csv": _participant_codebook,
    "sessions.csv": _session_codebook,
    "trials.csv": _trial_codebook,
    "survey_responses.csv": _survey_codebook,
    "perception.csv": _perception_codebook,
    "events.csv": _event_codebook,
    "samples.csv": _sample_codebook,
    "codebook.csv": _codebook_codebook,
}
#: Every column of every exported file, in file and column order.
CODEBOOK: Final[tuple[CodebookEntry, ...]] = tuple(
    e for name in FILE_COLUMNS for e in _CODEBOOK_PARTS[name]()
)
