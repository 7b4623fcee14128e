"""Streaming export of the study database to CSV, with a codebook of every column.

``export_study(engine, out_dir)`` writes, each as ``<name>.part`` renamed when
complete:

- ``participants.csv``: one row per participant: pseudonymous code, seed, plan
  generator and version, and the demographics answers (raw, ``declined`` kept)
  with the instrument's hash. The experimenter's ``notes`` are never exported.
- ``sessions.csv``: one row per session with its participant's code (the
  tablet token's hash is never exported).
- ``trials.csv``: one row per trial: what was asked (phase, step, round,
  position in the pair, the alpha condition ``alpha_mode`` + ``alpha_initial``,
  delta, task, goal pose), what happened and the metrics, and the participant's code.
- ``survey_responses.csv``: one row per answered item (long format): raw and
  scored, instrument hash, item position, the participant's code.
- ``perception.csv``: one row per perception round of every session: the
  round's alphas (from the participant's plan), the accepted trial of each
  position, the answer and whether it was correct.
- ``events.csv``: every event, the study runner's (step actions, deviations) included.
- ``samples.csv``: one row per control tick.
- ``codebook.csv``: one row per column of every file: file, column, type, unit, meaning,
  values (the vocabulary of a categorical column). It is generated: from the models'
  column ``info`` (``backend.storage.models``), the vocabularies
  (``backend.vocabulary``) and the instruments, and here only for the columns the
  export derives (participant codes, demographics, perception rounds). Every row also
  holds the ``codebook_version`` (``CODEBOOK_VERSION``) the export was written with.

Memory stays flat whatever the size: every file is written from a streaming
cursor (rows fetched in chunks), never from a whole table in memory.

CSV conventions (all files; the codebook repeats them):

- floats: shortest decimal that reads back to the identical double
  (round-trip exact); notation may differ between SQLite and PostgreSQL
  exports (``1e-05`` vs ``0.00001``), the values do not;
- an empty field is NULL: for floats, a value that was not finite (see
  ``backend.storage.models``: ``theta_d`` undefined, ``input_age`` no input);
  an empty string is written ``""``;
- booleans: ``1``/``0``;
- times of day: ISO 8601 UTC, ``2026-05-09T07:35:25.123456Z``;
- JSON columns: compact JSON text.

``samples.csv`` rows are ordered by (trial_id, tick), ``perception.csv`` by
(session_id, round), the other files by id. The big file takes the fastest
route each database has:

- SQLite: the ADBC SQLite driver reads blocks of rows (per trial, tick ranges)
  into Arrow record batches and ``pyarrow.csv`` formats them, both in C++ with
  the GIL released, on ``workers`` threads; the main thread writes the blocks
  in order. (About twice the speed of the ``sqlite3`` CLI's own CSV output,
  which also rounds floats to 15 digits; see ``bench.bench_export``.) The
  samples of trials created after the export started are not included.
- PostgreSQL: ``COPY (SELECT ...) TO STDOUT WITH (FORMAT csv)`` streamed
  through psycopg, float output set to shortest-exact.
- Any other database: Python's ``csv`` over a server-side cursor.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as dt
import json
import logging
import math
import os
import sqlite3
import threading
import time
import urllib.parse
from collections import deque
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from sqlalchemy import (
    JSON,
    Boolean,
    Column,
    Connection,
    Double,
    Engine,
    Integer,
    Select,
    String,
    Table,
    case,
    func,
    select,
)

from backend.storage.db import json_dumps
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
from backend.study.instruments import DEMOGRAPHICS, INSTRUMENTS, PERCEPTION
from backend.study.plan import Plan, PlanError, load_plan
from backend.vocabulary import PerceptionAnswer

log = logging.getLogger(__name__)

Progress = Callable[[str], None]

#: Typical size of one samples.csv row (bytes), for sizing the blocks in flight.
_CSV_BYTES_PER_ROW: Final = 820
#: How long a reader waits on a transient SQLite lock before failing (ms).
_BUSY_TIMEOUT_MS: Final = 10_000
#: The smallest SQLite integer: the tick of the type-witness row, sorted before every real tick.
_WITNESS_TICK: Final = -(2**63)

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
#: The perception test's comparison item ("Which trial had more assistance?").
PERCEPTION_ITEM: Final = "more_assistance"
assert PERCEPTION_ITEM in {i.id for i in PERCEPTION.items}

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


@dataclass
class ExportResult:
    """What ``export_study`` wrote: rows per file (header excluded) and seconds per file."""

    out_dir: Path
    rows: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    #: How samples.csv was made: "sqlite-adbc-arrow", "postgresql-copy" or "python-csv".
    samples_route: str = ""

    @property
    def files(self) -> dict[str, Path]:
        """Path of each file written."""
        return {name: self.out_dir / name for name in self.rows}


def export_study(
    engine: Engine,
    out_dir: str | os.PathLike[str],
    *,
    trial_ids: Sequence[int] | None = None,
    progress: Progress | None = None,
    workers: int = 2,
    block_rows: int = 16_384,
    files: Collection[str] | None = None,
) -> ExportResult:
    """Write every file of ``FILE_COLUMNS`` into ``out_dir`` (see the module docstring).

    ``files`` writes only those of them (e.g. all but samples.csv, for an analysis
    of trial-level data); ``ValueError`` names any that is not an exported file.

    ``trial_ids`` limits the export to those trials: trials, samples and
    events of those trials (events outside any trial are then left out), and
    the sessions those trials belong to, with their participants, survey
    responses and perception rounds. ``workers`` threads and ``block_rows``
    rows per block tune the SQLite route; ``progress`` gets a line now and then.
    """
    unknown = sorted(set(files or ()) - set(FILE_COLUMNS))
    if unknown:
        raise ValueError(
            f"not exported files: {', '.join(unknown)} (files: {', '.join(FILE_COLUMNS)})"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = ExportResult(out_dir=out)
    ids = None if trial_ids is None else sorted({int(i) for i in trial_ids})

    def timed(name: str, fn: Callable[[Path], int]) -> None:
        t0 = time.perf_counter()
        part = out / f"{name}.part"
        n = fn(part)
        part.replace(out / name)
        result.rows[name] = n
        result.seconds[name] = time.perf_counter() - t0
        if progress is not None:
            progress(f"{name}: {n:,} rows in {result.seconds[name]:.2f} s")

    trials_t, events_t = _table(Trial), _table(Event)
    sessions_t, survey_t = _table(StudySession), _table(SurveyResponse)
    in_sessions = None if ids is None else _sessions_of_trials(ids)

    def write_samples(path: Path) -> int:
        name = engine.dialect.name
        if name == "sqlite":
            result.samples_route = "sqlite-adbc-arrow"
            return export_samples_sqlite(
                _sqlite_path(engine),
                path,
                trial_ids=ids,
                workers=workers,
                block_rows=block_rows,
                progress=progress,
            )
        if name == "postgresql":
            result.samples_route = "postgresql-copy"
            return export_samples_postgres(engine, path, trial_ids=ids)
        result.samples_route = "python-csv"
        samples_t = _table(SampleRow)
        return _export_table(
            engine,
            samples_t,
            path,
            None if ids is None else samples_t.c.trial_id.in_(ids),
            [samples_t.c.trial_id, samples_t.c.tick],
        )

    writers: dict[str, Callable[[Path], int]] = {
        "participants.csv": lambda p: _export_select(
            engine, _participants_select(in_sessions), "participants.csv", p
        ),
        "sessions.csv": lambda p: _export_select(
            engine,
            _sessions_select(None if in_sessions is None else sessions_t.c.id.in_(in_sessions)),
            "sessions.csv",
            p,
        ),
        "trials.csv": lambda p: _export_select(
            engine,
            _trials_select(None if ids is None else trials_t.c.id.in_(ids)),
            "trials.csv",
            p,
        ),
        "survey_responses.csv": lambda p: _export_select(
            engine,
            _survey_select(None if in_sessions is None else survey_t.c.session_id.in_(in_sessions)),
            "survey_responses.csv",
            p,
        ),
        "perception.csv": lambda p: _export_perception(
            engine, p, None if in_sessions is None else sessions_t.c.id.in_(in_sessions)
        ),
        "events.csv": lambda p: _export_table(
            engine,
            events_t,
            p,
            None if ids is None else events_t.c.trial_id.in_(ids),
            [events_t.c.id],
        ),
        "samples.csv": write_samples,
        "codebook.csv": _write_codebook,
    }
    assert list(writers) == list(FILE_COLUMNS)
    for name, write in writers.items():
        if files is None or name in files:
            timed(name, write)
    return result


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


def _export_select(
    engine: Engine, stmt: Select[Any], name: str, path: Path, chunk_rows: int = 5000
) -> int:
    """Write the rows of ``stmt`` (whose columns are file ``name``'s header) to ``path``.

    The rows are fetched ``chunk_rows`` at a time (a server-side cursor on PostgreSQL).
    """
    header = tuple(stmt.selected_columns.keys())
    if header != FILE_COLUMNS[name]:  # pragma: no cover - a programming error
        raise AssertionError(f"{name}: query gives {header}, header is {FILE_COLUMNS[name]}")
    n = 0
    with engine.connect() as conn, path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        result = conn.execution_options(stream_results=True, yield_per=chunk_rows).execute(stmt)
        for rows in result.partitions():
            w.writerows([[format_value(v) for v in row] for row in rows])
            n += len(rows)
    return n


@dataclass(frozen=True)
class _RoundSteps:
    """One perception round of a plan and the ids of its steps (None when the plan lacks one)."""

    round: int
    alpha_first: float
    alpha_second: float
    delta: float
    correct_answer: str
    first_step: str | None
    second_step: str | None
    survey_step: str | None


def _plan_rounds(plan: Plan) -> list[_RoundSteps]:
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
        _RoundSteps(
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


def _accepted_trials(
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


def _perception_answers(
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


def _session_rounds(session_id: int, plan_json: Any) -> list[_RoundSteps]:
    """The perception rounds of a session's stored plan (none, logged, if it cannot be read)."""
    if plan_json is None:
        return []
    try:
        return _plan_rounds(load_plan(plan_json))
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
            accepted = _accepted_trials(lookup, session_ids, trial_steps)
            answers = _perception_answers(lookup, session_ids, survey_steps)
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
                        None if answer is None else answer == r.correct_answer,
                    )


def _export_perception(engine: Engine, path: Path, where: Any) -> int:
    """perception.csv: one row per round of every session (``perception_rows``)."""
    n = 0
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(FILE_COLUMNS["perception.csv"])
        for row in perception_rows(engine, where):
            w.writerow([format_value(v) for v in row])
            n += 1
    return n


def format_value(value: Any) -> str:  # noqa: PLR0911
    """A Python value as CSV text by the export's conventions (None -> empty)."""
    if value is None:
        return ""
    if value is True:
        return "1"
    if value is False:
        return "0"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    if isinstance(value, dt.datetime):
        if value.tzinfo is None:
            value = value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    if isinstance(value, dict | list):
        return json_dumps(value)
    return str(value)


def _export_table(
    engine: Engine, table: Table, path: Path, where: Any, order_by: list[Any], chunk: int = 5000
) -> int:
    stmt = select(table).order_by(*order_by)
    if where is not None:
        stmt = stmt.where(where)
    n = 0
    with engine.connect() as conn, path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow([c.name for c in table.columns])
        result = conn.execution_options(stream_results=True, yield_per=chunk).execute(stmt)
        for rows in result.partitions():
            w.writerows([[format_value(v) for v in row] for row in rows])
            n += len(rows)
    return n


def _write_codebook(path: Path) -> int:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(FILE_COLUMNS["codebook.csv"])
        for e in CODEBOOK:
            w.writerow(
                [e.file, e.column, e.type, e.unit, e.meaning, "|".join(e.values), CODEBOOK_VERSION]
            )
    return len(CODEBOOK)


# -- SQLite: ADBC + Arrow ------------------------------------------------------------------


def _sqlite_path(engine: Engine) -> str:
    db = engine.url.database
    if not db or db == ":memory:" or db.startswith("file:"):
        raise ValueError(f"the fast SQLite export needs a database file, not {db!r}")
    return os.path.abspath(db)


def _witness(col: Any) -> str:
    """A literal of the column's type, for the first row ADBC infers Arrow types from."""
    if col.name == "tick":
        return str(_WITNESS_TICK)
    if isinstance(col.type, Double):
        return "0.0"
    if isinstance(col.type, Integer | Boolean):
        return "0"
    if isinstance(col.type, String):
        return "''"
    raise TypeError(f"no witness for column {col.name} of type {col.type}")  # pragma: no cover


def _sqlite_block_sql() -> str:
    """One block's query: a witness row, then the block's samples in tick order.

    ADBC's SQLite driver infers each column's Arrow type from the values of the
    first batch; a float column that starts with NULLs would be taken for an
    integer one and fail later. The witness row (tick = the smallest integer,
    so ``ORDER BY tick`` puts it first) pins the types and is dropped after.
    SQLite merges the two parts in index order (no sort).
    """
    cols = list(SampleRow.__table__.columns)
    witness = ", ".join(f"{_witness(c)} AS {c.name}" for c in cols)
    names = ", ".join(c.name for c in cols)
    return (
        f"SELECT {witness} UNION ALL SELECT {names} FROM samples "
        "WHERE trial_id = ? AND tick >= ? AND tick < ? ORDER BY tick"
    )


def _sqlite_blocks(path: str, trial_ids: Sequence[int] | None, block_rows: int) -> list[Any]:
    """(trial_id, tick_lo, tick_hi) blocks covering every sample there is now, in order."""
    con = sqlite3.connect(
        f"file:{urllib.parse.quote(path)}?mode=ro", uri=True, timeout=_BUSY_TIMEOUT_MS / 1000
    )
    try:
        if trial_ids is None:
            ids: list[int] = []
            nxt = con.execute("SELECT min(trial_id) FROM samples").fetchone()[0]
            while nxt is not None:
                ids.append(int(nxt))
                nxt = con.execute(
                    "SELECT min(trial_id) FROM samples WHERE trial_id > ?", (nxt,)
                ).fetchone()[0]
        else:
            ids = list(trial_ids)
        blocks = []
        for tid in ids:
            lo, hi = con.execute(
                "SELECT min(tick), max(tick) FROM samples WHERE trial_id = ?", (tid,)
            ).fetchone()
            if lo is None:
                continue
            for start in range(int(lo), int(hi) + 1, block_rows):
                blocks.append((tid, start, min(start + block_rows, int(hi) + 1)))
        return blocks
    finally:
        con.close()


def export_samples_sqlite(
    path: str,
    out: str | os.PathLike[str],
    *,
    trial_ids: Sequence[int] | None = None,
    workers: int = 2,
    block_rows: int = 16_384,
    in_flight_mb: float = 160.0,
    progress: Progress | None = None,
) -> int:
    """Write the samples of the SQLite database file ``path`` to CSV file ``out``; return rows.

    ``workers`` threads each read a block of ``block_rows`` rows (ADBC) and
    format it (Arrow CSV) while the calling thread writes finished blocks in
    order. About ``in_flight_mb`` MB of blocks may wait to be written, so
    the workers keep going while a write is slow (the kernel throttles a
    writer once the page cache holds too much unwritten data); memory is
    bounded by that, whatever the table size.
    """
    # Imported here: only the SQLite route needs them, and pyarrow takes a while to load.
    import adbc_driver_sqlite.dbapi as adbc_sqlite  # noqa: PLC0415
    import pyarrow as pa  # type: ignore[import-untyped]  # noqa: PLC0415
    import pyarrow.csv as pacsv  # type: ignore[import-untyped]  # noqa: PLC0415

    uri = f"file:{urllib.parse.quote(path)}?mode=ro"
    blocks = _sqlite_blocks(path, trial_ids, block_rows)
    sql = _sqlite_block_sql()
    options = pacsv.WriteOptions(include_header=False, quoting_style="needed")
    local = threading.local()
    connections: list[Any] = []
    lock = threading.Lock()

    def work(block: tuple[int, int, int]) -> tuple[int, Any]:
        con = getattr(local, "con", None)
        if con is None:
            con = adbc_sqlite.connect(uri, autocommit=True)
            with lock:
                connections.append(con)
            # Without a busy timeout a reader fails at once on a transient lock (WAL
            # recovery, a checkpoint by the last connection closing, a concurrent open).
            with con.cursor() as init:
                init.execute(f"PRAGMA busy_timeout = {_BUSY_TIMEOUT_MS}")
                init.fetchall()
            local.con = con
        cur = con.cursor()
        try:
            cur.adbc_statement.set_options(**{"adbc.sqlite.query.batch_rows": str(block_rows + 1)})
            cur.execute(sql, block)
            table = cur.fetch_arrow_table()
        finally:
            cur.close()
        table = table.slice(1)  # the witness row
        sink = pa.BufferOutputStream()
        if table.num_rows:
            pacsv.write_csv(table, sink, options)
        return table.num_rows, sink.getvalue()

    ahead = max(1, int(in_flight_mb * 1e6 / (block_rows * _CSV_BYTES_PER_ROW)))
    n = 0
    next_report = time.perf_counter() + 2.0
    try:
        with open(out, "wb") as f, ThreadPoolExecutor(max(1, workers)) as pool:
            f.write((",".join(SAMPLE_COLUMNS) + "\n").encode())
            for rows, buf in _in_order(pool, work, blocks, ahead):
                f.write(buf)
                n += rows
                if progress is not None and time.perf_counter() >= next_report:
                    progress(f"samples.csv: {n:,} rows")
                    next_report = time.perf_counter() + 2.0
    finally:
        for con in connections:
            con.close()
    return n


def _in_order(
    pool: ThreadPoolExecutor, fn: Callable[[Any], Any], items: Sequence[Any], ahead: int
) -> Iterator[Any]:
    """``fn(item)`` for every item on ``pool``, yielded in order, at most ``ahead`` in flight."""
    pending: deque[Future[Any]] = deque()
    it = iter(items)
    for item in it:
        pending.append(pool.submit(fn, item))
        if len(pending) >= ahead:
            break
    while pending:
        done = pending.popleft().result()
        item = next(it, None)
        if item is not None:
            pending.append(pool.submit(fn, item))
        yield done


# -- PostgreSQL: COPY ----------------------------------------------------------------------


def samples_copy_sql(trial_ids: Sequence[int] | None = None) -> str:
    """The ``COPY ... TO STDOUT`` statement of the PostgreSQL samples export."""
    cols = []
    for c in SampleRow.__table__.columns:
        cols.append(f"{c.name}::int AS {c.name}" if isinstance(c.type, Boolean) else c.name)
    where = ""
    if trial_ids is not None:
        ids = ",".join(str(int(i)) for i in trial_ids) or "NULL"
        where = f" WHERE trial_id IN ({ids})"
    return (
        f"COPY (SELECT {', '.join(cols)} FROM samples{where} ORDER BY trial_id, tick) "
        "TO STDOUT WITH (FORMAT csv, HEADER true, FORCE_QUOTE (grasp_phase))"
    )


def export_samples_postgres(
    engine: Engine, out: str | os.PathLike[str], *, trial_ids: Sequence[int] | None = None
) -> int:
    """Write the samples to CSV file ``out`` with PostgreSQL's ``COPY``; return rows."""
    with engine.connect() as conn, open(out, "wb") as f:
        conn.exec_driver_sql("SET LOCAL extra_float_digits = 1")  # shortest exact floats
        raw = conn.connection.driver_connection
        assert raw is not None
        with raw.cursor() as cur, cur.copy(samples_copy_sql(trial_ids)) as copy:
            for data in copy:
                f.write(data)
            n = cur.rowcount
        conn.rollback()
    return int(n)


def read_codebook(path: str | os.PathLike[str]) -> list[dict[str, str]]:
    """The rows of an exported ``codebook.csv`` as dicts."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def codebook_json() -> str:
    """The codebook as JSON (for the API)."""
    return json.dumps([dataclasses.asdict(e) for e in CODEBOOK], ensure_ascii=False)
