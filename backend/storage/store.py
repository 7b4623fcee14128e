"""The storage the running service uses: one database, one writer thread, one repository.

``DatabaseTrialStore.open(url)`` makes the engine, migrates the database to
head, marks the trials a crash left 'running' as 'interrupted', and starts the
``SampleWriter``. It is what ``backend.control.service.TrialStore`` asks for:

- ``create_trial`` commits at once and returns the id;
- ``recorder_for`` and ``add_event`` only enqueue (safe on the control thread
  and in async handlers); events are committed in order with the samples;
- ``finish_trial`` waits until the trial's samples are committed, then stores
  the outcome and the metrics (call it off the control thread).

``open(url, writer=False)`` is for tools (``soalab export``) that may run
beside a live server: no migration, no crash recovery, no writer thread;
events are then inserted directly.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
import os
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from sqlalchemy import Connection, Engine, inspect

from backend.storage.db import current_revision, make_engine, upgrade
from backend.storage.models import EVENT_COLUMNS, TRIAL_COLUMNS, Trial
from backend.storage.recorder import Recorder
from backend.storage.repository import Repository
from backend.storage.writer import SampleWriter

log = logging.getLogger(__name__)


class TrialSpecLike(Protocol):
    """What a trial request carries (``backend.control.service.TrialSpec``)."""

    @property
    def task(self) -> str: ...
    @property
    def goal(self) -> str: ...
    @property
    def alpha_mode(self) -> str: ...
    @property
    def alpha(self) -> float: ...


def _assistance_columns(spec: TrialSpecLike) -> dict[str, Any] | None:
    """The trial columns of ``spec``'s assistance options, if it carries any."""
    assistance = getattr(spec, "assistance", None)
    return None if assistance is None else dict(assistance.columns())


class StorageError(RuntimeError):
    """The database cannot be used as it is; the message says why."""


def trial_dict(trial: Trial) -> dict[str, Any]:
    """A trial as a plain dict of its columns (datetimes stay ``datetime``, UTC)."""
    return {name: getattr(trial, name) for name in TRIAL_COLUMNS}


class DatabaseTrialStore:
    """Trials, samples and events in one database; see the module docstring."""

    def __init__(self, engine: Engine, writer: SampleWriter | None) -> None:
        self.engine = engine
        self.writer = writer
        self.repo = Repository(engine)

    @classmethod
    def open(
        cls,
        url: str,
        *,
        commit_interval_s: float = 0.02,
        writer: bool = True,
        flush_timeout_s: float = 10.0,
    ) -> DatabaseTrialStore:
        """Open the database at ``url`` (see the module docstring for ``writer``).

        ``commit_interval_s`` (s) is how often the writer commits;
        ``flush_timeout_s`` (s) how long ``finish_trial`` and ``close`` wait
        for the writer.
        """
        engine = make_engine(url)
        try:
            if writer:
                upgrade(engine)
                interrupted = Repository(engine).mark_running_as_interrupted()
                if interrupted:
                    log.warning("trials %s were left running: marked interrupted", interrupted)
                w: SampleWriter | None = SampleWriter(engine, interval_s=commit_interval_s)
            else:
                if current_revision(engine) is None and not inspect(engine).has_table("trials"):
                    raise StorageError(
                        f"{engine.url.render_as_string()} has no SoA Lab tables "
                        "(start the server once, or run `uv run alembic upgrade head`)"
                    )
                w = None
        except Exception:
            engine.dispose()
            raise
        store = cls(engine, w)
        store.flush_timeout_s = flush_timeout_s
        return store

    flush_timeout_s: float = 10.0

    @property
    def label(self) -> str:
        """The database, for logs and the health page (no password)."""
        url = self.engine.url
        if url.get_backend_name() == "sqlite":
            return f"sqlite:{os.path.abspath(url.database or '')}"
        return url.render_as_string(hide_password=True)

    # -- what the control service calls --------------------------------------------------

    def create_trial(
        self,
        spec: TrialSpecLike,
        *,
        robot: str,
        rate_hz: float,
        settings: dict[str, Any],
        study: Mapping[str, Any] | None = None,
        with_trial: Callable[[Connection, int], object] | None = None,
    ) -> int:
        """Insert a running trial for ``spec`` and commit; return its id.

        ``study``: the plan's coordinates of a study trial (session, phase, step ...);
        ``with_trial(conn, trial_id)``: more writes in the row's transaction (see
        ``Repository.create_trial``).
        """
        return self.repo.create_trial(
            task=spec.task,
            goal=spec.goal,
            alpha_mode=spec.alpha_mode,
            alpha_initial=float(spec.alpha),
            control_rate_hz=rate_hz,
            robot=robot,
            settings=settings,
            study=study,
            assistance=_assistance_columns(spec),
            with_trial=with_trial,
        )

    def recorder_for(self, trial_id: int) -> Recorder:
        """A non-blocking recorder of trial ``trial_id``'s samples."""
        if self.writer is None:
            raise StorageError("this store was opened without a writer")
        return self.writer.recorder_for(trial_id)

    def add_event(
        self,
        kind: str,
        *,
        trial_id: int | None = None,
        t: float | None = None,
        detail: dict[str, Any] | None = None,
        at: dt.datetime | None = None,
    ) -> None:
        """Record an event (enqueued, ordered with the samples; never blocks on the database)."""
        if self.writer is None:
            self.repo.add_event(kind, detail, trial_id=trial_id, t=t, at=at)
        else:
            self.writer.add_event(kind, detail, trial_id=trial_id, t=t, at=at)

    def finish_trial(
        self,
        trial_id: int,
        status: str,
        grasp_success: bool | None,
        *,
        grasp_success_first_close: bool | None = None,
    ) -> None:
        """Wait for the trial's samples to be committed, then store its outcome and metrics.

        ``grasp_success`` is the robot's verdict (the twin: held and rose),
        ``grasp_success_first_close`` the paper's (inside the gripper after its
        first closing); None when there is none.

        If the writer cannot commit within ``flush_timeout_s`` the metrics are
        computed from what was committed, and a warning says so.
        """
        if self.writer is not None and not self.writer.flush(self.flush_timeout_s):
            log.warning(
                "trial %d: samples still pending after %.1f s; metrics from the committed ones",
                trial_id,
                self.flush_timeout_s,
            )
        self.repo.finish_trial(
            trial_id, status, grasp_success, grasp_success_first_close=grasp_success_first_close
        )

    # -- what the API and the CLI call ---------------------------------------------------

    def list_trials(self, limit: int = 20) -> list[dict[str, Any]]:
        """The newest ``limit`` trials with their metrics, newest first."""
        return [trial_dict(t) for t in self.repo.list_trials(limit)]

    def get_trial(self, trial_id: int) -> dict[str, Any] | None:
        """One trial with its metrics, or None."""
        trial = self.repo.get_trial(trial_id)
        return None if trial is None else trial_dict(trial)

    def list_events(self, trial_id: int | None = None, limit: int = 1000) -> list[dict[str, Any]]:
        """Committed events in the order they were stored (of one trial, or all); ``limit`` max."""
        return [
            {name: getattr(e, name) for name in EVENT_COLUMNS}
            for e in self.repo.list_events(trial_id, limit)
        ]

    def writer_stats(self) -> dict[str, Any] | None:
        """The writer's counters (rows enqueued, committed, rejected, pending; lag in ms)."""
        return None if self.writer is None else dataclasses.asdict(self.writer.stats())

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything enqueued so far is committed (default: ``flush_timeout_s``)."""
        if self.writer is None:
            return True
        return self.writer.flush(self.flush_timeout_s if timeout is None else timeout)

    def close(self) -> bool:
        """Flush and stop the writer, release the database; False if samples were lost."""
        ok = True
        try:
            if self.writer is not None:
                ok = self.writer.close(self.flush_timeout_s)
        finally:
            self.engine.dispose()
        return ok
