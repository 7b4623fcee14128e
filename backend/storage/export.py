"""Streaming export of the study database to CSV: trials, samples, events and a codebook.

``export_study(engine, out_dir)`` writes ``trials.csv``, ``samples.csv``,
``events.csv`` and ``codebook.csv`` (one row per column of every file: file,
column, type, unit, meaning). Each file is written as ``<name>.part`` and
renamed when complete. Memory stays flat whatever the size: nothing reads a
whole table.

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

``samples.csv`` rows are ordered by (trial_id, tick), as are the other files by
id. The big file takes the fastest route each database has:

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
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from sqlalchemy import Boolean, Double, Engine, Integer, String, Table, select

from backend.storage.db import json_dumps
from backend.storage.models import (
    EVENT_COLUMNS,
    SAMPLE_COLUMNS,
    TRIAL_COLUMNS,
    Event,
    SampleRow,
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

_CONVENTIONS: Final = (
    "Floats are the shortest decimal that reads back to the identical double. "
    "An empty field is NULL (for floats: not finite). Booleans are 1/0. Times of day "
    "are ISO 8601 UTC (…Z). Strings may be quoted."
)


@dataclass(frozen=True)
class CodebookEntry:
    """One column of one exported file."""

    file: str
    column: str
    type: str
    unit: str
    meaning: str


def _e(file: str, column: str, type_: str, unit: str, meaning: str) -> CodebookEntry:
    return CodebookEntry(file, column, type_, unit, meaning)


_VEC_MEANING: Final = {
    "a_user": "user's commanded TCP velocity (joystick), base frame",
    "a_robot": "robot's autonomous TCP velocity command (toward the goal), base frame",
    "a_out": "TCP velocity command after arbitration, goal rule and safety limits, base frame",
    "v_sent": "TCP velocity the driver reports it actually sent, base frame",
}


def _sample_codebook() -> list[CodebookEntry]:
    f = "samples.csv"
    out = [
        _e(f, "trial_id", "integer", "", "trial (trials.csv id)"),
        _e(f, "tick", "integer", "tick", "control tick index within the trial, from 0"),
        _e(f, "t", "float", "s", "loop time of the tick (control loop clock)"),
        _e(
            f,
            "alpha",
            "float",
            "1",
            "arbitration weight in [0, 1]: a_out = alpha·a_robot + "
            "(1−alpha)·a_user (directions); fixed or the participant's dial",
        ),
        _e(f, "joy_x", "float", "1", "joystick left/right axis in [-1, 1], right positive"),
        _e(f, "joy_y", "float", "1", "joystick forward/back axis in [-1, 1], away positive"),
        _e(f, "joy_twist", "float", "1", "joystick twist in [-1, 1], positive raises the TCP"),
        _e(f, "grasp_button", "boolean", "", "grasp button held (1) at this tick"),
        _e(
            f,
            "input_age",
            "float",
            "s",
            "age of the input used at this tick; empty = no input received yet (infinite age)",
        ),
    ]
    for vec, meaning in _VEC_MEANING.items():
        for ax in "xyz":
            out.append(_e(f, f"{vec}_{ax}", "float", "m/s", f"{meaning}, {ax} component"))
    out.append(
        _e(
            f,
            "theta_d",
            "float",
            "rad",
            "disagreement angle between a_out and a_user, "
            "atan2(|a_out×a_user|, a_out·a_user); empty = undefined (either is zero)",
        )
    )
    for ax in "xyz":
        out.append(_e(f, f"p_tcp_{ax}", "float", "m", f"TCP position, base frame, {ax}"))
    for ax in "wxyz":
        out.append(
            _e(f, f"quat_tcp_{ax}", "float", "1", f"TCP orientation quaternion (w, x, y, z), {ax}")
        )
    for i in range(1, 8):
        out.append(_e(f, f"q{i}", "float", "rad", f"arm joint {i} angle"))
    for i in range(1, 8):
        out.append(_e(f, f"dq{i}", "float", "rad/s", f"arm joint {i} velocity"))
    out += [
        _e(f, "gripper_opening", "float", "m", "distance between the gripper's finger pads"),
        _e(
            f,
            "grasp_phase",
            "string",
            "",
            "grasp action: idle, approach, close, lift, succeeded, failed",
        ),
        _e(
            f,
            "stale_input",
            "boolean",
            "",
            "newest input older than the timeout or absent: zero command",
        ),
        _e(f, "speed_limited", "boolean", "", "the speed limit scaled the command down"),
        _e(f, "workspace_limited", "boolean", "", "the workspace box removed part of the command"),
        _e(
            f,
            "goal_limited",
            "boolean",
            "",
            "the goal rule (slow down, stop at the goal) changed the command",
        ),
        _e(f, "estop", "boolean", "", "the emergency stop was engaged: zero command"),
    ]
    return out


def _trial_codebook() -> list[CodebookEntry]:
    f = "trials.csv"
    return [
        _e(f, "id", "integer", "", "trial id"),
        _e(f, "task", "string", "", "task (object to grasp)"),
        _e(f, "goal", "string", "", "goal pose name"),
        _e(
            f,
            "alpha_mode",
            "string",
            "",
            "fixed (alpha set by the protocol) or dial (participant's dial)",
        ),
        _e(f, "alpha_initial", "float", "1", "alpha at the start of the trial, in [0, 1]"),
        _e(f, "control_rate_hz", "float", "Hz", "control loop rate"),
        _e(f, "robot", "string", "", "robot driver name"),
        _e(f, "settings", "json", "", "every setting in force for the trial"),
        _e(f, "session_id", "integer", "", "study session (empty until the protocol tables exist)"),
        _e(f, "phase", "string", "", "study protocol phase"),
        _e(f, "step", "string", "", "study protocol step"),
        _e(f, "started_at", "timestamp", "UTC", "wall-clock start"),
        _e(
            f,
            "ended_at",
            "timestamp",
            "UTC",
            "wall-clock end; empty while running or when interrupted by a crash",
        ),
        _e(f, "status", "string", "", "running, ok, aborted or interrupted (crash)"),
        _e(
            f,
            "grasp_success",
            "boolean",
            "",
            "object lifted (1), not (0), empty = no grasp verdict",
        ),
        _e(f, "duration_s", "float", "s", "loop time from the first to the last sample"),
        _e(
            f,
            "path_length_m",
            "float",
            "m",
            "TCP path length: sum of |Δp_tcp| between consecutive samples",
        ),
        _e(f, "alpha_mean", "float", "1", "mean alpha over the samples"),
        _e(f, "alpha_std", "float", "1", "population standard deviation of alpha over the samples"),
        _e(
            f,
            "alpha_changes",
            "integer",
            "count",
            "samples whose alpha differs from the previous sample's",
        ),
        _e(
            f,
            "theta_d_mean_rad",
            "float",
            "rad",
            "mean theta_d over the samples where it is defined (empty theta_d skipped)",
        ),
        _e(f, "samples_count", "integer", "count", "samples recorded"),
    ]


def _event_codebook() -> list[CodebookEntry]:
    f = "events.csv"
    return [
        _e(f, "id", "integer", "", "event id (increasing in the order events were stored)"),
        _e(f, "trial_id", "integer", "", "trial, empty for events outside a trial"),
        _e(f, "at", "timestamp", "UTC", "wall-clock time of the event"),
        _e(f, "t", "float", "s", "loop time of the event, empty when not from the loop"),
        _e(
            f,
            "kind",
            "string",
            "",
            "alpha_change, button, grasp_start, grasp_result, estop, "
            "stale_input, lease_change, input_rejected, trial_start, trial_end, ...",
        ),
        _e(f, "detail", "json", "", "kind-specific details"),
    ]


def _codebook_codebook() -> list[CodebookEntry]:
    f = "codebook.csv"
    return [
        _e(f, "file", "string", "", "exported file the column belongs to"),
        _e(f, "column", "string", "", "column name (the file's header)"),
        _e(f, "type", "string", "", "integer, float, boolean, string, timestamp or json"),
        _e(f, "unit", "string", "", "unit of the values (1 = dimensionless; empty = none)"),
        _e(f, "meaning", "string", "", "what the column holds. " + _CONVENTIONS),
    ]


#: Every column of every exported file, in file and column order.
CODEBOOK: Final[tuple[CodebookEntry, ...]] = (
    *_trial_codebook(),
    *_sample_codebook(),
    *_event_codebook(),
    *_codebook_codebook(),
)
#: The header of each exported file.
FILE_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "trials.csv": TRIAL_COLUMNS,
    "samples.csv": SAMPLE_COLUMNS,
    "events.csv": EVENT_COLUMNS,
    "codebook.csv": ("file", "column", "type", "unit", "meaning"),
}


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
) -> ExportResult:
    """Write trials.csv, samples.csv, events.csv and codebook.csv into ``out_dir``.

    ``trial_ids`` limits the export to those trials (events outside any trial
    are then left out). ``workers`` threads and ``block_rows`` rows per block
    tune the SQLite route; ``progress`` gets a line now and then.
    """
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

    trials_t: Table = Trial.__table__  # type: ignore[assignment]
    events_t: Table = Event.__table__  # type: ignore[assignment]
    timed(
        "trials.csv",
        lambda p: _export_table(
            engine, trials_t, p, None if ids is None else trials_t.c.id.in_(ids), [trials_t.c.id]
        ),
    )
    name = engine.dialect.name
    if name == "sqlite":
        result.samples_route = "sqlite-adbc-arrow"
        timed(
            "samples.csv",
            lambda p: export_samples_sqlite(
                _sqlite_path(engine),
                p,
                trial_ids=ids,
                workers=workers,
                block_rows=block_rows,
                progress=progress,
            ),
        )
    elif name == "postgresql":
        result.samples_route = "postgresql-copy"
        timed("samples.csv", lambda p: export_samples_postgres(engine, p, trial_ids=ids))
    else:
        result.samples_route = "python-csv"
        samples_t: Table = SampleRow.__table__  # type: ignore[assignment]
        timed(
            "samples.csv",
            lambda p: _export_table(
                engine,
                samples_t,
                p,
                None if ids is None else samples_t.c.trial_id.in_(ids),
                [samples_t.c.trial_id, samples_t.c.tick],
            ),
        )
    timed(
        "events.csv",
        lambda p: _export_table(
            engine,
            events_t,
            p,
            None if ids is None else events_t.c.trial_id.in_(ids),
            [events_t.c.id],
        ),
    )
    timed("codebook.csv", _write_codebook)
    return result


# -- generic route (trials, events; samples on other databases) -------------------------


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
            w.writerow([e.file, e.column, e.type, e.unit, e.meaning])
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
    return json.dumps([e.__dict__ for e in CODEBOOK], ensure_ascii=False)
