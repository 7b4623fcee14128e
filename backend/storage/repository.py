"""Trials and events: create, finish (with the trial's metrics), list, recover after a crash.

Every method commits before it returns. ``Repository`` returns detached
``Trial`` objects, readable after their session closed.

Metrics (``finish_trial``, ``compute_metrics``) are computed from the trial's
*committed* samples: when the samples come through a ``SampleWriter``, call
``writer.flush()`` first. They are a streaming pass over the samples in tick
order (``chunk_rows`` at a time), so memory does not grow with the trial; the
rules are ``backend.storage.measures``'s.
They cover the trial proper: samples marked ``before_start`` (the dial turned
after the trial was armed, before it started) are left out.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
from sqlalchemy import Connection, Engine, Select, bindparam, case, false, insert, select, update
from sqlalchemy.orm import Session

from backend.crash_points import START_TRIAL_COMMITTED, START_TRIAL_UNCOMMITTED, crash_point
from backend.storage.measures import TrialMeasures, TrialMetrics
from backend.storage.models import ALPHA_MODES, TRIAL_STATUSES, Event, SampleRow, Trial
from backend.vocabulary import (
    AlphaCap,
    AlphaMode,
    EventKind,
    GoalSource,
    GraspPhase,
    TrialStatus,
    checked,
)

log = logging.getLogger(__name__)

#: The columns of ``trials`` a study trial sets at its start (the plan's coordinates).
#: The trial columns of the assistance options (``backend.control.assistance``).
ASSISTANCE_TRIAL_FIELDS: tuple[str, ...] = (
    "alpha_cap",
    "theta_max_rad",
    "goal_source",
    "goal_candidates",
    "goal_threshold",
)
STUDY_TRIAL_FIELDS: tuple[str, ...] = (
    "session_id",
    "phase",
    "step",
    "round",
    "pair_position",
    "delta",
    "alpha_shown",
    "data_collection",
    "attempt",
)

#: Statuses a finished trial may get.
FINAL_STATUSES = tuple(s for s in TRIAL_STATUSES if s != TrialStatus.RUNNING)


class TrialNotFoundError(LookupError):
    """No trial has that id."""


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _aware(at: dt.datetime | None) -> dt.datetime:
    """``at`` (now when None), refused when naive: a naive time of day is ambiguous."""
    if at is None:
        return _utcnow()
    if at.tzinfo is None or at.utcoffset() is None:
        raise ValueError(f"naive datetime {at!r}: give an aware one (UTC)")
    return at


class Repository:
    """Trial and event storage on ``engine``; each method is one committed transaction."""

    def __init__(self, engine: Engine, *, chunk_rows: int = 20_000) -> None:
        self.engine = engine
        self.chunk_rows = chunk_rows

    # -- trials ------------------------------------------------------------------------

    def create_trial(
        self,
        *,
        task: str,
        goal: str,
        alpha_mode: str,
        alpha_initial: float,
        control_rate_hz: float,
        robot: str,
        settings: Mapping[str, Any] | None = None,
        study: Mapping[str, Any] | None = None,
        assistance: Mapping[str, Any] | None = None,
        started_at: dt.datetime | None = None,
        with_trial: Callable[[Connection, int], object] | None = None,
    ) -> int:
        """Insert a running trial and commit; return its id.

        ``alpha_mode`` is ``'fixed'`` or ``'dial'``; ``alpha_initial`` in
        [0, 1]; ``control_rate_hz`` in Hz; ``settings`` is the JSON of every
        setting in force; ``started_at`` (UTC) defaults to now. ``study`` holds
        the plan's coordinates of a study trial (``STUDY_TRIAL_FIELDS``);
        ``assistance`` the assistance options that ran (``ASSISTANCE_TRIAL_FIELDS``:
        ``backend.control.assistance.Assistance.columns``), the paper's when absent.
        ``with_trial(conn, trial_id)`` writes what belongs with the row (a study
        session's transition) in the same transaction: both commit, or neither
        (it raising rolls the row back).
        """
        unknown = set(study or {}) - set(STUDY_TRIAL_FIELDS)
        if unknown:
            raise ValueError(f"unknown study fields {sorted(unknown)}; known: {STUDY_TRIAL_FIELDS}")
        unknown = set(assistance or {}) - set(ASSISTANCE_TRIAL_FIELDS)
        if unknown:
            raise ValueError(
                f"unknown assistance fields {sorted(unknown)}; known: {ASSISTANCE_TRIAL_FIELDS}"
            )
        assist = dict(assistance or {})
        if "alpha_cap" in assist:
            assist["alpha_cap"] = checked(AlphaCap, assist["alpha_cap"])
        if "goal_source" in assist:
            assist["goal_source"] = checked(GoalSource, assist["goal_source"])
        if alpha_mode not in ALPHA_MODES:
            raise ValueError(f"alpha_mode must be one of {ALPHA_MODES}, got {alpha_mode!r}")
        if not 0.0 <= alpha_initial <= 1.0:
            raise ValueError(f"alpha_initial must be in [0, 1], got {alpha_initial}")
        if not control_rate_hz > 0:
            raise ValueError(f"control_rate_hz must be > 0, got {control_rate_hz}")
        values = {
            "task": task,
            "goal": goal,
            "alpha_mode": checked(AlphaMode, alpha_mode),
            "alpha_initial": float(alpha_initial),
            "control_rate_hz": float(control_rate_hz),
            "robot": robot,
            "settings": dict(settings or {}),
            **dict(study or {}),
            **assist,
            "started_at": _aware(started_at),
            "status": TrialStatus.RUNNING,
        }
        with self.engine.begin() as conn:
            trial_id = conn.execute(insert(Trial).values(**values).returning(Trial.id)).scalar_one()
            if with_trial is not None:
                with_trial(conn, int(trial_id))
            crash_point(START_TRIAL_UNCOMMITTED)
        crash_point(START_TRIAL_COMMITTED)
        log.info("trial %d started: %s/%s, alpha %s", trial_id, task, goal, alpha_mode)
        return int(trial_id)

    def finish_trial(
        self,
        trial_id: int,
        status: str,
        grasp_success: bool | None = None,
        *,
        grasp_success_first_close: bool | None = None,
        ended_at: dt.datetime | None = None,
    ) -> Trial:
        """Set the outcome and the metrics of trial ``trial_id`` from its committed samples.

        ``status`` is ``'ok'``, ``'aborted'`` or ``'interrupted'``; ``grasp_success``
        the robot's verdict (the twin: held and rose) and ``grasp_success_first_close``
        the paper's (the object inside the gripper after its first closing), None
        when there is none; ``ended_at`` (UTC) defaults to now. Finishing a finished
        trial again recomputes it.
        """
        if status not in FINAL_STATUSES:
            raise ValueError(f"status must be one of {FINAL_STATUSES}, got {status!r}")
        if self.get_trial(trial_id) is None:
            raise TrialNotFoundError(f"no trial {trial_id}")
        metrics = self.compute_metrics(trial_id)
        with self.engine.begin() as conn:
            conn.execute(
                update(Trial)
                .where(Trial.id == trial_id)
                .values(
                    status=checked(TrialStatus, status),
                    grasp_success=grasp_success,
                    grasp_success_first_close=grasp_success_first_close,
                    ended_at=_aware(ended_at),
                    **metrics.as_columns(),
                )
            )
        log.info("trial %d finished: %s, %d samples", trial_id, status, metrics.samples_count)
        trial = self.get_trial(trial_id)
        assert trial is not None
        return trial

    def get_trial(self, trial_id: int) -> Trial | None:
        """The trial with id ``trial_id``, or None."""
        with Session(self.engine, expire_on_commit=False) as session:
            return session.get(Trial, trial_id)

    def list_trials(self, limit: int = 100, offset: int = 0) -> list[Trial]:
        """The newest ``limit`` trials (by id, newest first), skipping ``offset``."""
        with Session(self.engine, expire_on_commit=False) as session:
            stmt = select(Trial).order_by(Trial.id.desc()).limit(limit).offset(offset)
            return list(session.scalars(stmt))

    def mark_running_as_interrupted(self) -> list[int]:
        """At start-up after a crash: every trial still 'running' becomes 'interrupted'.

        Each gets its metrics from the samples that were committed before the
        crash; ``ended_at`` stays NULL (the moment of the crash is unknown) and
        ``grasp_success`` NULL. Returns the ids of the trials changed.
        """
        with self.engine.connect() as conn:
            ids = [
                int(i)
                for i in conn.scalars(
                    select(Trial.id).where(Trial.status == TrialStatus.RUNNING).order_by(Trial.id)
                )
            ]
        for trial_id in ids:
            metrics = self.compute_metrics(trial_id)
            with self.engine.begin() as conn:
                conn.execute(
                    update(Trial)
                    .where(Trial.id == trial_id, Trial.status == TrialStatus.RUNNING)
                    .values(status=TrialStatus.INTERRUPTED, **metrics.as_columns())
                )
            log.warning(
                "trial %d was still running (crash?): marked interrupted, %d samples kept",
                trial_id,
                metrics.samples_count,
            )
        return ids

    def compute_metrics(self, trial_id: int) -> TrialMetrics:
        """The metrics of trial ``trial_id`` from its committed samples (see the module doc)."""
        s = SampleRow
        grasping = case((s.grasp_phase == GraspPhase.IDLE.value, 0), else_=1)
        stmt = (
            select(s.t, s.alpha, s.theta_d, s.p_tcp_x, s.p_tcp_y, s.p_tcp_z, grasping)
            .where(s.trial_id == bindparam("trial_id"), s.before_start == false())
            .order_by(s.tick)
        )
        measures = TrialMeasures()
        with self.engine.connect() as conn:
            if self.engine.dialect.name == "sqlite":
                chunks = self._sqlite_chunks(conn, stmt, trial_id)
            else:
                result = conn.execution_options(
                    stream_results=True, yield_per=self.chunk_rows
                ).execute(stmt, {"trial_id": trial_id})
                # Plain tuples: numpy probes a Row for the array protocols, and each
                # probe of a Row raises and catches inside SQLAlchemy (about 50x slower).
                chunks = ([tuple(row) for row in chunk] for chunk in result.partitions())
            for chunk in chunks:
                a = np.array(chunk, dtype=float)  # None -> nan
                if a.shape[0]:
                    measures.add(a[:, 0], a[:, 1], a[:, 2], a[:, 3:6], a[:, 6])
        return measures.result()

    def _sqlite_chunks(
        self, conn: Connection, stmt: Select[Any], trial_id: int
    ) -> Iterator[list[tuple[Any, ...]]]:
        """The rows of ``stmt`` for ``trial_id``, ``chunk_rows`` tuples at a time.

        Straight from the driver's cursor (it steps through the result as it is
        fetched, so memory stays bounded): its rows are plain tuples already, where
        SQLAlchemy's result builds a ``Row`` per row to be turned back into a tuple
        (a third of ``compute_metrics``'s instructions per sample, at every trial's end).
        """
        compiled = stmt.compile(dialect=self.engine.dialect)
        params = compiled.construct_params({"trial_id": trial_id})
        assert compiled.positiontup is not None  # SQLite's paramstyle is positional
        raw = conn.connection.driver_connection
        assert raw is not None
        cur = raw.cursor()
        try:
            cur.execute(str(compiled), tuple(params[name] for name in compiled.positiontup))
            while chunk := cur.fetchmany(self.chunk_rows):
                yield chunk
        finally:
            cur.close()

    # -- events ------------------------------------------------------------------------

    def add_event(
        self,
        kind: str,
        detail: Mapping[str, Any] | None = None,
        *,
        trial_id: int | None = None,
        t: float | None = None,
        at: dt.datetime | None = None,
    ) -> int:
        """Insert one event now and commit; return its id.

        ``at`` (UTC) defaults to now; ``t`` is the loop time (s) or None. For
        events that must be ordered with a trial's samples, use
        ``SampleWriter.add_event`` instead.
        """
        values = {
            "trial_id": trial_id,
            "at": _aware(at),
            "t": t if t is None or math.isfinite(t) else None,
            "kind": checked(EventKind, kind),
            "detail": dict(detail or {}),
        }
        with self.engine.begin() as conn:
            event_id = conn.execute(insert(Event).values(**values).returning(Event.id)).scalar_one()
        return int(event_id)

    def list_events(self, trial_id: int | None = None, limit: int = 1000) -> list[Event]:
        """Events in id order: of trial ``trial_id``, or all when None; at most ``limit``."""
        stmt = select(Event).order_by(Event.id).limit(limit)
        if trial_id is not None:
            stmt = stmt.where(Event.trial_id == trial_id)
        with Session(self.engine, expire_on_commit=False) as session:
            return list(session.scalars(stmt))
