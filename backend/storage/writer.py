"""The background writer: the control loop enqueues, one thread converts and commits.

``SampleWriter(engine)`` starts a daemon thread. ``writer.recorder_for(trial_id)``
gives the control loop a ``Recorder`` whose ``append(sample)`` only appends a
``(trial_id, sample)`` tuple to a ``collections.deque`` (atomic under the GIL,
no lock, no database work, no conversion): the control thread never waits on
storage. The writer thread wakes every ``interval_s`` (default 20 ms), takes
everything queued, flattens the samples to rows and inserts them in one
transaction (SQLite: ``executemany`` on the driver; PostgreSQL: binary ``COPY
... FROM STDIN``, 2-4x faster than ``executemany`` there), in chunks of at
most ``max_batch`` rows. So a sample is normally
committed within ``interval_s`` plus the insert time of one batch, far below
the 100 ms the study needs.

Events (``add_event``) go through the same queue and the same transactions, so
an event enqueued after a sample is never committed before it.

Failures: a commit that fails for a reason that may pass (database locked,
server restarted, connection lost) is retried with exponential backoff
(``retry_initial_s`` doubling up to ``retry_max_s``) with the same rows, while
new samples keep queueing; every failed attempt is logged and counted. A batch
the database refuses for good (integrity or data error, e.g. a duplicate tick
or an unknown trial, or an event detail that is not JSON) is bisected until
the offending rows are isolated; those are logged at ERROR and counted in
``rejected``, the rest are committed. Nothing is dropped without a log line
and a counter: ``close`` that cannot commit everything within its timeout
logs how many samples were lost.

Lag: ``max_commit_lag_ms`` is an upper bound on the age of the oldest sample
of each committed batch: commit time minus the previous drain of the queue
(every sample of a batch was enqueued after that drain). It costs the
producer nothing. ``commit_lags_ms()`` has the figure of recent batches.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from itertools import groupby
from typing import Any, Literal

from sqlalchemy import Boolean, Double, Engine, Integer, String, insert
from sqlalchemy.engine import Connection
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError, StatementError

from backend.control.sample import Sample
from backend.storage.models import SAMPLE_COLUMNS, Event, SampleRow
from backend.storage.rows import BOOL_FLAGS, INT_FLAGS, sample_rows
from backend.vocabulary import EventKind, checked

log = logging.getLogger(__name__)

InsertMethod = Literal["auto", "executemany", "copy"]

#: PostgreSQL type of each samples column type, for binary COPY.
_PG_TYPES: dict[type, str] = {Integer: "int4", Double: "float8", Boolean: "bool", String: "text"}
#: How many rejected rows of one batch are logged one by one (the rest are summed up).
_MAX_REJECTION_LOGS = 10


class WriterClosedError(RuntimeError):
    """A sample or event was given to a writer that is closed."""


@dataclass(frozen=True)
class WriterStats:
    """A snapshot of a writer's counters (counts of rows; lag in ms)."""

    enqueued_samples: int
    enqueued_events: int
    committed_samples: int
    committed_events: int
    #: Rows refused for good by the database (each logged at ERROR).
    rejected: int
    #: Samples and events enqueued and not yet committed (nor rejected).
    pending: int
    #: Transactions committed.
    batches: int
    #: Commit attempts that failed and were retried.
    failed_attempts: int
    #: Upper bound of the age of the oldest sample of any committed batch (ms).
    max_commit_lag_ms: float
    last_error: str | None
    alive: bool


@dataclass(frozen=True, slots=True)
class _EventItem:
    values: dict[str, Any]


class TrialRecorder:
    """The ``Recorder`` the control loop writes one trial's samples to.

    ``append`` enqueues ``(trial_id, sample)`` and counts it; it never blocks.
    It raises ``WriterClosedError`` once the writer is closed, rather than
    losing the sample unnoticed.
    """

    __slots__ = ("_put", "_writer", "appended", "trial_id")

    def __init__(self, writer: SampleWriter, trial_id: int) -> None:
        self._writer = writer
        self._put = writer._queue.append
        self.trial_id = trial_id
        #: Samples appended so far (written by the producer thread only).
        self.appended = 0

    def append(self, sample: Sample) -> None:
        """Enqueue ``sample`` for the writer thread; returns at once."""
        if self._writer._closed:
            raise WriterClosedError(f"writer closed: sample {sample.tick} of trial {self.trial_id}")
        self._put((self.trial_id, sample))
        self.appended += 1


class SampleWriter:
    """Stores samples and events from a background thread; see the module docstring.

    ``interval_s`` (s) is how often the thread commits what is queued (the
    study needs every sample committed within 100 ms: keep it ≤ 0.05);
    ``max_batch`` (rows) caps one transaction; ``retry_initial_s`` and
    ``retry_max_s`` (s) bound the backoff between failed attempts.
    ``insert_method``: ``"auto"`` is ``COPY`` on PostgreSQL and ``executemany``
    elsewhere.
    """

    def __init__(
        self,
        engine: Engine,
        *,
        interval_s: float = 0.02,
        max_batch: int = 2000,
        retry_initial_s: float = 0.05,
        retry_max_s: float = 2.0,
        insert_method: InsertMethod = "auto",
        name: str = "sample-writer",
    ) -> None:
        if not 0 < interval_s <= 1.0:
            raise ValueError(f"interval_s must be in (0, 1] s, got {interval_s}")
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if engine.dialect.name == "sqlite" and engine.url.database in (None, "", ":memory:"):
            raise ValueError(
                "an in-memory SQLite database is private to one connection: use a file"
            )
        self.engine = engine
        self.interval_s = interval_s
        self.max_batch = max_batch
        self.retry_initial_s = retry_initial_s
        self.retry_max_s = retry_max_s
        if insert_method == "auto":
            insert_method = "copy" if engine.dialect.name == "postgresql" else "executemany"
        if insert_method == "copy" and engine.dialect.name != "postgresql":
            raise ValueError("insert_method='copy' needs PostgreSQL")
        self.insert_method: InsertMethod = insert_method
        # SQLite binds the integers 0/1 faster than bools and stores the same; others: bools.
        self._flags = INT_FLAGS if engine.dialect.name == "sqlite" else BOOL_FLAGS
        self._queue: deque[Any] = deque()
        self._wake = threading.Event()
        self._give_up = threading.Event()
        self._closed = False
        self._stopping = False
        self._close_result: bool | None = None
        self._recorders: list[TrialRecorder] = []
        self._lock = threading.Lock()  # guards _recorders and _events_enqueued
        self._events_enqueued = 0
        self._committed_samples = 0
        self._committed_events = 0
        self._rejected = 0
        self._batches = 0
        self._failed_attempts = 0
        self._max_lag_s = 0.0
        self._lags_ms: deque[float] = deque(maxlen=100_000)
        self._last_error: str | None = None
        dbapi = engine.dialect.dbapi
        self._permanent: tuple[type[BaseException], ...] = (
            IntegrityError,
            DataError,
            *(getattr(dbapi, n) for n in ("IntegrityError", "DataError") if hasattr(dbapi, n)),
        )
        cols = ", ".join(SAMPLE_COLUMNS)
        if engine.dialect.paramstyle == "qmark":
            marks = ", ".join("?" * len(SAMPLE_COLUMNS))
        else:
            marks = ", ".join(["%s"] * len(SAMPLE_COLUMNS))
        self._insert_sql = f"INSERT INTO samples ({cols}) VALUES ({marks})"
        self._copy_sql = f"COPY samples ({cols}) FROM STDIN (FORMAT BINARY)"
        self._copy_types = [_PG_TYPES[type(c.type)] for c in SampleRow.__table__.columns]
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # -- producer side ---------------------------------------------------------------

    def recorder_for(self, trial_id: int) -> TrialRecorder:
        """A recorder that enqueues samples of trial ``trial_id`` (which must exist)."""
        if self._closed:
            raise WriterClosedError("writer closed")
        rec = TrialRecorder(self, int(trial_id))
        with self._lock:
            self._recorders.append(rec)
        return rec

    def add_event(
        self,
        kind: str,
        detail: dict[str, Any] | None = None,
        *,
        trial_id: int | None = None,
        t: float | None = None,
        at: dt.datetime | None = None,
    ) -> None:
        """Enqueue an event (committed with, and never before, the samples enqueued earlier).

        ``at`` (UTC) defaults to now; ``t`` is the loop time (s) if the event
        came from the loop. ``detail`` is JSON (non-finite floats become null).
        ``kind`` must be an ``EventKind`` (ValueError otherwise, nothing enqueued).
        """
        if self._closed:
            raise WriterClosedError(f"writer closed: event {kind!r}")
        if at is not None and (at.tzinfo is None or at.utcoffset() is None):
            raise ValueError(f"naive datetime {at!r}: give an aware one (UTC)")
        values = {
            "trial_id": trial_id,
            "at": at or dt.datetime.now(dt.UTC),
            "t": t if t is None or math.isfinite(t) else None,
            "kind": checked(EventKind, kind),
            "detail": detail or {},
        }
        with self._lock:
            self._events_enqueued += 1
        self._queue.append(_EventItem(values))

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything enqueued so far is committed; False if ``timeout`` (s) passed."""
        if not self._thread.is_alive():
            return self._pending() == 0
        done = threading.Event()
        self._queue.append(done)
        self._wake.set()
        return done.wait(timeout)

    def close(self, timeout: float = 10.0) -> bool:
        """Flush (waiting at most ``timeout`` s) and stop the thread; True if nothing was lost.

        If the database stays unreachable past ``timeout``, the writer gives up:
        it logs at ERROR how many samples and events were not stored, and
        returns False.
        """
        if self._close_result is not None:
            return self._close_result
        self._closed = True
        ok = self.flush(timeout)
        self._stopping = True
        if not ok:
            self._give_up.set()
        self._wake.set()
        self._thread.join(timeout=max(1.0, self.retry_max_s + 1.0))
        stats = self.stats()
        if stats.pending:
            log.error(
                "writer closed with %d samples/events NOT stored (database unreachable: %s)",
                stats.pending,
                stats.last_error,
            )
            ok = False
        else:
            log.info(
                "writer closed: %d samples, %d events committed in %d batches; "
                "%d failed attempts, %d rejected, max commit lag %.1f ms",
                stats.committed_samples,
                stats.committed_events,
                stats.batches,
                stats.failed_attempts,
                stats.rejected,
                stats.max_commit_lag_ms,
            )
        self._close_result = ok
        return ok

    def __enter__(self) -> SampleWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- figures -----------------------------------------------------------------------

    def _enqueued(self) -> tuple[int, int]:
        with self._lock:
            return sum(r.appended for r in self._recorders), self._events_enqueued

    def _pending(self) -> int:
        samples, events = self._enqueued()
        return samples + events - self._committed_samples - self._committed_events - self._rejected

    def stats(self) -> WriterStats:
        """The counters now."""
        samples, events = self._enqueued()
        return WriterStats(
            enqueued_samples=samples,
            enqueued_events=events,
            committed_samples=self._committed_samples,
            committed_events=self._committed_events,
            rejected=self._rejected,
            pending=samples
            + events
            - self._committed_samples
            - self._committed_events
            - self._rejected,
            batches=self._batches,
            failed_attempts=self._failed_attempts,
            max_commit_lag_ms=self._max_lag_s * 1e3,
            last_error=self._last_error,
            alive=self._thread.is_alive(),
        )

    def commit_lags_ms(self) -> list[float]:
        """Commit-lag bound of each of the last (up to 100 000) batches (ms)."""
        return list(self._lags_ms)

    # -- the writer thread -------------------------------------------------------------

    def _run(self) -> None:
        queue = self._queue
        prev_drain = time.perf_counter()
        while True:
            self._wake.wait(max(0.0, prev_drain + self.interval_s - time.perf_counter()))
            self._wake.clear()
            drained_at = time.perf_counter()
            items: list[Any] = []
            pop = queue.popleft
            try:
                while True:
                    items.append(pop())
            except IndexError:
                pass
            if items:
                try:
                    self._process(items, prev_drain)
                except _GiveUpError:
                    return
                except Exception:  # pragma: no cover - a bug; keep the thread alive
                    log.exception("writer thread: unexpected error")
            prev_drain = drained_at
            if self._stopping and not queue:
                return

    def _process(self, items: list[Any], since: float) -> None:
        rows: list[tuple[Any, ...]] = []
        events: list[dict[str, Any]] = []
        markers: list[threading.Event] = []
        flags = self._flags
        max_batch = self.max_batch
        # Consecutive items of one kind at a time: the samples between two events are
        # flattened in one call (no per-sample dispatch), at most a batch's room at once.
        for kind, group in groupby(items, type):
            if kind is tuple:
                pending = list(group)
                start = 0
                while start < len(pending):
                    room = max_batch - len(rows) - len(events)
                    rows += sample_rows(pending[start : start + room], flags, self._malformed)
                    start += room
                    if len(rows) + len(events) >= max_batch:
                        self._commit(rows, events, since)
                        rows, events = [], []
            elif kind is _EventItem:
                for item in group:
                    events.append(item.values)
                    if len(rows) + len(events) >= max_batch:
                        self._commit(rows, events, since)
                        rows, events = [], []
            else:
                markers += group
        if rows or events:
            self._commit(rows, events, since)
        for m in markers:
            m.set()

    def _malformed(self, item: tuple[int, Sample], exc: Exception) -> None:
        """Count and log a sample ``sample_rows`` refused (wrong shapes, types or values)."""
        self._rejected += 1
        log.error("rejected a malformed sample of trial %s: %r", item[0], exc)

    def _insert(self, conn: Connection, rows: Sequence[tuple[Any, ...]], events: list[Any]) -> None:
        if rows:
            raw = conn.connection.driver_connection
            assert raw is not None
            if self.insert_method == "copy":
                with raw.cursor() as cur, cur.copy(self._copy_sql) as copy:
                    copy.set_types(self._copy_types)
                    for r in rows:
                        copy.write_row(r)
            else:
                # The driver's own executemany on the transaction's connection: the same
                # statement and transaction as ``exec_driver_sql``, without its layers
                # (the driver's errors are classified by ``_is_permanent`` just the same).
                cur = raw.cursor()
                try:
                    cur.executemany(self._insert_sql, rows)
                finally:
                    cur.close()
        if events:
            conn.execute(insert(Event), events)

    def _commit(self, rows: list[tuple[Any, ...]], events: list[Any], since: float) -> None:
        """Commit ``rows`` and ``events`` in one transaction, retrying until it works."""
        delay = self.retry_initial_s
        while True:
            if self._give_up.is_set():
                raise _GiveUpError
            try:
                with self.engine.begin() as conn:
                    self._insert(conn, rows, events)
            except Exception as exc:
                if self._is_permanent(exc):
                    self._reject(rows, events, exc, since)
                    return
                self._failed_attempts += 1
                self._last_error = f"{type(exc).__name__}: {exc}".splitlines()[0]
                log.warning(
                    "commit of %d samples and %d events failed (%s); retrying in %.2f s",
                    len(rows),
                    len(events),
                    self._last_error,
                    delay,
                )
                self._give_up.wait(delay)
                delay = min(delay * 2.0, self.retry_max_s)
                continue
            self._committed(len(rows), len(events), since)
            return

    def _is_permanent(self, exc: BaseException) -> bool:
        """Whether retrying ``exc`` cannot help: the data itself is refused.

        Integrity and data errors from the database, and errors raised before
        anything reached it (a value that cannot be bound or serialized). All
        else (locked, connection lost, server restarting, even a missing
        table) is retried: an operator can fix it while the samples wait.
        """
        if isinstance(exc, self._permanent):
            return True
        if isinstance(exc, StatementError) and not isinstance(exc, DBAPIError):
            return True
        return isinstance(exc, TypeError | ValueError)

    def _committed(self, n_rows: int, n_events: int, since: float) -> None:
        self._committed_samples += n_rows
        self._committed_events += n_events
        self._batches += 1
        lag = time.perf_counter() - since
        self._lags_ms.append(lag * 1e3)
        self._max_lag_s = max(self._max_lag_s, lag)

    def _reject(
        self, rows: list[tuple[Any, ...]], events: list[Any], exc: BaseException, since: float
    ) -> None:
        """Bisect a refused batch: commit what the database accepts, log and count the rest."""
        if len(rows) + len(events) == 1:
            self._rejected += 1
            if self._rejected <= _MAX_REJECTION_LOGS or _is_power_of_ten(self._rejected):
                what = (
                    f"sample tick {rows[0][1]} of trial {rows[0][0]}"
                    if rows
                    else f"event {events[0]['kind']!r}"
                )
                log.error(
                    "database refused %s: %s (%d rejected so far)",
                    what,
                    str(exc).splitlines()[0],
                    self._rejected,
                )
            return
        for part_rows, part_events in _halves(rows, events):
            if part_rows or part_events:
                self._commit(part_rows, part_events, since)


def _is_power_of_ten(n: int) -> bool:
    while n >= 10 and n % 10 == 0:
        n //= 10
    return n == 1


class _GiveUpError(Exception):
    """Raised in the writer thread when ``close`` stopped waiting for the database."""


def _halves(
    rows: list[tuple[Any, ...]], events: list[Any]
) -> Iterable[tuple[list[tuple[Any, ...]], list[Any]]]:
    """Split a batch in two (rows first), for bisecting a refused batch."""
    if len(rows) > 1 or (rows and events):
        if len(rows) > 1:
            mid = len(rows) // 2
            yield rows[:mid], []
            yield rows[mid:], events
        else:
            yield rows, []
            yield [], events
    else:
        mid = len(events) // 2
        yield [], events[:mid]
        yield [], events[mid:]
