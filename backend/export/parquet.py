"""The study export as Parquet: the CSV export's tables, columns and codebook, typed.

``export_study_parquet(engine, out_dir)`` writes ``<table>.parquet`` for every
file of ``export.FILE_COLUMNS`` (``trials.csv`` → ``trials.parquet``), each as
``<name>.part`` renamed when complete, with the same rows in the same order as
the CSV files, and the same codebook (``codebook.parquet``; its ``file``
column names the tables by their CSV names). pandas, polars, R's arrow and
DuckDB read the files directly.

Each column's Arrow type comes from the codebook's type: integer → int64,
float → float64 (NULL stays NULL, not NaN), boolean → bool, string → string,
timestamp → timestamp[us, UTC], json → string (compact JSON text). Pages are
compressed with zstd; doubles are byte-stream-split, the other columns
dictionary-encoded.

Memory stays flat: every table is written in row groups of at most
``row_group_rows`` rows from a streaming cursor. The samples take the fastest
route each database has: on SQLite, blocks of rows read as Arrow record
batches by the ADBC driver on ``workers`` threads (as the CSV export does),
written in order; elsewhere, a server-side cursor.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import time
from collections.abc import Callable, Collection, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Final

from sqlalchemy import Engine, select

from backend.export.codebook import CODEBOOK, CODEBOOK_VERSION, FILE_COLUMNS
from backend.export.csv import (
    ExportResult,
    Progress,
    SqliteBlockReader,
    _in_order,
    _sqlite_blocks,
    _sqlite_path,
)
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
from backend.storage.models import Event, SampleRow, StudySession, SurveyResponse, Trial

#: Parquet's compression codec for every column.
COMPRESSION: Final = "zstd"


def parquet_name(csv_name: str) -> str:
    """The Parquet file of an exported CSV file: ``trials.csv`` → ``trials.parquet``."""
    return csv_name.removesuffix(".csv") + ".parquet"


def arrow_schema(csv_name: str) -> Any:
    """The Arrow schema of an exported file, from the codebook's types (``pyarrow.Schema``)."""
    import pyarrow as pa  # type: ignore[import-untyped]  # noqa: PLC0415

    types = {
        "integer": pa.int64(),
        "float": pa.float64(),
        "boolean": pa.bool_(),
        "string": pa.string(),
        "timestamp": pa.timestamp("us", tz="UTC"),
        "json": pa.string(),
    }
    entries = {e.column: e for e in CODEBOOK if e.file == csv_name}
    return pa.schema(
        [
            pa.field(c, types[entries[c].type], metadata={"unit": entries[c].unit})
            for c in FILE_COLUMNS[csv_name]
        ]
    )


def _python_column(kind: str, values: Iterable[Any]) -> list[Any]:
    """A column's Python values as Arrow takes them (JSON as text, floats NULL if not finite)."""
    if kind == "json":
        return [None if v is None else json_dumps(v) for v in values]
    if kind == "float":
        return [None if v is None or not math.isfinite(v) else v for v in values]
    if kind == "timestamp":
        return [
            None
            if v is None
            else (v if v.tzinfo is not None else v.replace(tzinfo=dt.UTC)).astimezone(dt.UTC)
            for v in values
        ]
    return list(values)


class _TableWriter:
    """Rows in, Parquet row groups out, for one exported file."""

    def __init__(self, path: Path, csv_name: str, row_group_rows: int) -> None:
        import pyarrow.parquet as pq  # type: ignore[import-untyped]  # noqa: PLC0415

        self.schema = arrow_schema(csv_name)
        self.kinds = [
            e.type
            for c in FILE_COLUMNS[csv_name]
            for e in CODEBOOK
            if e.file == csv_name and e.column == c
        ]
        self.row_group_rows = row_group_rows
        # Doubles are stored byte-stream-split (each byte of the value in its own stream,
        # which zstd compresses far better for measured quantities: about 1.5x smaller
        # samples on rehearsal data), the other columns dictionary-encoded.
        doubles = [f.name for f in self.schema if f.type == "double"]
        others = [f.name for f in self.schema if f.type != "double"]
        self.writer = pq.ParquetWriter(
            path,
            self.schema,
            compression=COMPRESSION,
            use_dictionary=others,
            use_byte_stream_split=doubles or False,
        )
        self.pending: list[Sequence[Any]] = []
        self.rows = 0

    def add(self, rows: Iterable[Sequence[Any]]) -> None:
        for row in rows:
            self.pending.append(row)
            if len(self.pending) >= self.row_group_rows:
                self._flush()

    def add_arrow(self, table: Any) -> None:
        """Add an Arrow table of the file's columns (cast to the file's schema)."""
        if table.num_rows:
            self._flush()
            self.writer.write_table(table.cast(self.schema), row_group_size=self.row_group_rows)
            self.rows += table.num_rows

    def _flush(self) -> None:
        import pyarrow as pa  # noqa: PLC0415

        if not self.pending:
            return
        columns = list(zip(*self.pending, strict=True))
        arrays = [
            pa.array(_python_column(kind, col), type=field.type)
            for kind, col, field in zip(self.kinds, columns, self.schema, strict=True)
        ]
        self.writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))
        self.rows += len(self.pending)
        self.pending = []

    def close(self) -> int:
        self._flush()
        self.writer.close()
        return self.rows


def _write_select(engine: Engine, stmt: Any, csv_name: str, path: Path, row_group_rows: int) -> int:
    header = tuple(stmt.selected_columns.keys())
    if header != FILE_COLUMNS[csv_name]:  # pragma: no cover - a programming error
        raise AssertionError(
            f"{csv_name}: query gives {header}, header is {FILE_COLUMNS[csv_name]}"
        )
    out = _TableWriter(path, csv_name, row_group_rows)
    try:
        with engine.connect() as conn:
            result = conn.execution_options(
                stream_results=True, yield_per=min(row_group_rows, 20_000)
            ).execute(stmt)
            for rows in result.partitions():
                out.add(rows)
    finally:
        n = out.close()
    return n


def _write_samples_sqlite(
    db_path: str,
    path: Path,
    trial_ids: Sequence[int] | None,
    workers: int,
    block_rows: int,
    in_flight_blocks: int,
) -> int:
    blocks = _sqlite_blocks(db_path, trial_ids, block_rows)
    reader = SqliteBlockReader(db_path, block_rows)
    out = _TableWriter(path, "samples.csv", block_rows)
    try:
        with ThreadPoolExecutor(max(1, workers)) as pool:
            for table in _in_order(pool, reader.read, blocks, in_flight_blocks):
                out.add_arrow(table)
    finally:
        n = out.close()
        reader.close()
    return n


def export_study_parquet(
    engine: Engine,
    out_dir: str | os.PathLike[str],
    *,
    trial_ids: Sequence[int] | None = None,
    progress: Progress | None = None,
    workers: int = 2,
    block_rows: int = 65_536,
    row_group_rows: int = 65_536,
    files: Collection[str] | None = None,
) -> ExportResult:
    """Write every exported file as Parquet into ``out_dir`` (see the module docstring).

    ``files`` (CSV names, e.g. ``trials.csv``) writes only those, as ``export_study``'s does.

    ``trial_ids`` limits the export as ``export_study``'s does. ``block_rows``
    samples per block (and row group) on the SQLite route; other tables are
    written in row groups of ``row_group_rows``.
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
    trials_t, events_t, samples_t = _table(Trial), _table(Event), _table(SampleRow)
    sessions_t, survey_t = _table(StudySession), _table(SurveyResponse)
    in_sessions = None if ids is None else _sessions_of_trials(ids)
    rg = row_group_rows

    def sel(stmt: Any, name: str) -> Callable[[Path], int]:
        return lambda p: _write_select(engine, stmt, name, p, rg)

    def samples(p: Path) -> int:
        if engine.dialect.name == "sqlite":
            result.samples_route = "sqlite-adbc-arrow"
            engine.dispose()  # no sqlite3 connection open beside ADBC's (backend.export.process)
            return _write_samples_sqlite(
                _sqlite_path(engine), p, ids, workers, block_rows, in_flight_blocks=2 * workers
            )
        result.samples_route = "python-cursor"
        stmt = select(samples_t).order_by(samples_t.c.trial_id, samples_t.c.tick)
        if ids is not None:
            stmt = stmt.where(samples_t.c.trial_id.in_(ids))
        return _write_select(engine, stmt, "samples.csv", p, rg)

    def perception(p: Path) -> int:
        w = _TableWriter(p, "perception.csv", rg)
        try:
            where = None if in_sessions is None else sessions_t.c.id.in_(in_sessions)
            w.add(perception_rows(engine, where))
        finally:
            n = w.close()
        return n

    def codebook(p: Path) -> int:
        w = _TableWriter(p, "codebook.csv", rg)
        try:
            w.add(
                (e.file, e.column, e.type, e.unit, e.meaning, "|".join(e.values), CODEBOOK_VERSION)
                for e in CODEBOOK
            )
        finally:
            n = w.close()
        return n

    events = select(events_t).order_by(events_t.c.id)
    if ids is not None:
        events = events.where(events_t.c.trial_id.in_(ids))
    writers: dict[str, Callable[[Path], int]] = {
        "participants.csv": sel(_participants_select(in_sessions), "participants.csv"),
        "sessions.csv": sel(
            _sessions_select(None if in_sessions is None else sessions_t.c.id.in_(in_sessions)),
            "sessions.csv",
        ),
        "trials.csv": sel(
            _trials_select(None if ids is None else trials_t.c.id.in_(ids)), "trials.csv"
        ),
        "survey_responses.csv": sel(
            _survey_select(None if in_sessions is None else survey_t.c.session_id.in_(in_sessions)),
            "survey_responses.csv",
        ),
        "perception.csv": perception,
        "events.csv": sel(events, "events.csv"),
        "samples.csv": samples,
        "codebook.csv": codebook,
    }
    assert list(writers) == list(FILE_COLUMNS)
    for csv_name, write in writers.items():
        if files is not None and csv_name not in files:
            continue
        name = parquet_name(csv_name)
        t0 = time.perf_counter()
        part = out / f"{name}.part"
        n = write(part)
        part.replace(out / name)
        result.rows[name] = n
        result.seconds[name] = time.perf_counter() - t0
        if progress is not None:
            progress(f"{name}: {n:,} rows in {result.seconds[name]:.2f} s")
    return result
