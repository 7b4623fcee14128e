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
from collections.abc import Callable, Collection, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from sqlalchemy import (
    Boolean,
    Double,
    Engine,
    Integer,
    Select,
    String,
    Table,
    select,
)

from backend.export.codebook import CODEBOOK, CODEBOOK_VERSION, FILE_COLUMNS
from backend.export.queries import (
    _participants_select,
    _sessions_of_trials,
    _sessions_select,
    _survey_select,
    _table,
    _trials_select,
    perception_rows,
)
from backend.storage.db import json_dumps
from backend.storage.models import (
    SAMPLE_COLUMNS,
    Event,
    SampleRow,
    StudySession,
    SurveyResponse,
    Trial,
)

log = logging.getLogger(__name__)

Progress = Callable[[str], None]

#: Typical size of one samples.csv row (bytes), for sizing the blocks in flight.
_CSV_BYTES_PER_ROW: Final = 820
#: How long a reader waits on a transient SQLite lock before failing (ms).
_BUSY_TIMEOUT_MS: Final = 10_000
#: The smallest SQLite integer: the tick of the type-witness row, sorted before every real tick.
_WITNESS_TICK: Final = -(2**63)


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
            # ADBC reads with a SQLite library of its own: none of this process's sqlite3
            # connections may be open meanwhile (see backend.export.process).
            engine.dispose()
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
    import pyarrow as pa  # type: ignore[import-untyped]  # noqa: PLC0415
    import pyarrow.csv as pacsv  # type: ignore[import-untyped]  # noqa: PLC0415

    blocks = _sqlite_blocks(path, trial_ids, block_rows)
    options = pacsv.WriteOptions(include_header=False, quoting_style="needed")
    reader = SqliteBlockReader(path, block_rows)

    def work(block: tuple[int, int, int]) -> tuple[int, Any]:
        table = reader.read(block)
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
        reader.close()
    return n


class SqliteBlockReader:
    """Blocks of a SQLite database file's samples as Arrow tables (ADBC), for a thread pool.

    Each thread that calls :meth:`read` gets its own read-only connection, with a busy
    timeout; ``read(block)`` takes one of ``_sqlite_blocks``' blocks and returns its rows
    (the witness row dropped); :meth:`close` closes every connection opened.
    """

    def __init__(self, path: str, block_rows: int) -> None:
        # Imported here: only the SQLite route needs it.
        import adbc_driver_sqlite.dbapi as adbc_sqlite  # noqa: PLC0415

        self._connect = adbc_sqlite.connect
        self._uri = f"file:{urllib.parse.quote(path)}?mode=ro"
        self._sql = _sqlite_block_sql()
        self._batch_rows = str(block_rows + 1)
        self._local = threading.local()
        self._connections: list[Any] = []
        self._lock = threading.Lock()

    def read(self, block: tuple[int, int, int]) -> Any:
        """The rows of ``block`` (an Arrow table), read on this thread's connection."""
        con = getattr(self._local, "con", None)
        if con is None:
            con = self._connect(self._uri, autocommit=True)
            with self._lock:
                self._connections.append(con)
            # Without a busy timeout a reader fails at once on a transient lock (WAL
            # recovery, a checkpoint by the last connection closing, a concurrent open).
            with con.cursor() as init:
                init.execute(f"PRAGMA busy_timeout = {_BUSY_TIMEOUT_MS}")
                init.fetchall()
            self._local.con = con
        cur = con.cursor()
        try:
            cur.adbc_statement.set_options(**{"adbc.sqlite.query.batch_rows": self._batch_rows})
            cur.execute(self._sql, block)
            return cur.fetch_arrow_table().slice(1)  # the witness row
        finally:
            cur.close()

    def close(self) -> None:
        """Close every connection the readers opened."""
        with self._lock:
            for con in self._connections:
                con.close()
            self._connections.clear()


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
