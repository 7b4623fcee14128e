"""A recorded trial, read back for replay: from the study database or from an export.

A :class:`TrialRecording` holds what the replay shows of one trial, as arrays
indexed by sample (tick order, the ticks before the start included): loop time
``t`` (s), the arm's joint angles ``q`` (rad), the gripper's opening (m), the
TCP pose, alpha (requested and used), theta_d (rad, NaN where undefined) and
the three command vectors (m/s). The trial's row gives the task, the goal and
the condition.

Sources: :func:`load_from_database` (a database URL; only the columns it has
are read, so a database of an older schema replays too) and
:func:`load_from_export` (an export folder or zip, ``samples`` and ``trials``
as Parquet or CSV; a CSV is read in chunks, keeping only the trial's rows).
A trial that is not there, or has no samples, raises :class:`ReplayError`
naming it.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Sample columns the replay needs; without them a trial cannot be replayed.
REQUIRED_SAMPLE_COLUMNS: Final[tuple[str, ...]] = (
    "tick",
    "t",
    "alpha",
    *(f"q{i}" for i in range(1, 8)),
    "gripper_opening",
    "p_tcp_x",
    "p_tcp_y",
    "p_tcp_z",
)
#: The object's pose (migration 0007; NULL on a real arm and in older samples).
OBJECT_COLUMNS: Final[tuple[str, ...]] = (
    "object_x",
    "object_y",
    "object_z",
    *(f"object_quat_{c}" for c in "wxyz"),
)
#: Sample columns read when present (NaN, or the fallback named in the code, when absent).
OPTIONAL_SAMPLE_COLUMNS: Final[tuple[str, ...]] = (
    "theta_d",
    "alpha_used",
    *(f"{v}_{c}" for v in ("a_user", "a_robot", "a_out") for c in "xyz"),
    *(f"quat_tcp_{c}" for c in "wxyz"),
    "grasp_phase",
    "before_start",
    "goal_posterior_1",
    "goal_posterior_2",
    "goal_posterior_3",
    *OBJECT_COLUMNS,
)
#: Trial columns the replay shows (only ``id``, ``task`` and ``goal`` are required).
TRIAL_COLUMNS: Final[tuple[str, ...]] = (
    "id",
    "task",
    "goal",
    "alpha_mode",
    "alpha_initial",
    "status",
    "grasp_success",
    "duration_s",
    "phase",
    "step",
    "round",
    "pair_position",
    "alpha_cap",
    "theta_max_rad",
    "goal_source",
    "goal_candidates",
)


class ReplayError(ValueError):
    """A trial cannot be replayed as asked; the message says why."""


@dataclass(frozen=True, eq=False)
class TrialRecording:
    """One trial's samples as arrays (one row per sample, tick order) and its trial row.

    ``t`` (n,) s, strictly increasing; ``q`` (n, 7) rad; ``gripper_opening`` (n,)
    m; ``p_tcp`` (n, 3) m; ``quat_tcp`` (n, 4) (w, x, y, z); ``alpha`` and
    ``alpha_used`` (n,); ``theta_d`` (n,) rad, NaN where undefined; ``a_user``,
    ``a_robot``, ``a_out`` (n, 3) m/s; ``grasp_phase`` (n,) text;
    ``before_start`` (n,) bool; ``goal_posterior`` (n, 3), NaN where unused;
    ``p_object`` (n, 3) m and ``quat_object`` (n, 4), NaN where not recorded.
    ``trial`` is the trial's row (column -> value, None where empty).
    ``source`` says where it was read from.
    """

    trial_id: int
    trial: Mapping[str, Any]
    source: str
    tick: npt.NDArray[np.int64]
    t: FloatArray
    q: FloatArray
    gripper_opening: FloatArray
    p_tcp: FloatArray
    quat_tcp: FloatArray
    alpha: FloatArray
    alpha_used: FloatArray
    theta_d: FloatArray
    a_user: FloatArray
    a_robot: FloatArray
    a_out: FloatArray
    grasp_phase: tuple[str, ...]
    before_start: npt.NDArray[np.bool_]
    goal_posterior: FloatArray
    p_object: FloatArray
    quat_object: FloatArray
    #: Columns the source lacked (an older schema or export): shown as a note.
    missing: tuple[str, ...] = field(default=())

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def task(self) -> str:
        """The trial's task (the object)."""
        return str(self.trial["task"])

    @property
    def goal(self) -> str:
        """The trial's goal pose name."""
        return str(self.trial["goal"])

    @property
    def t_start(self) -> float:
        """Loop time of the first sample (s)."""
        return float(self.t[0])

    @property
    def t_end(self) -> float:
        """Loop time of the last sample (s)."""
        return float(self.t[-1])

    @property
    def duration_s(self) -> float:
        """From the first to the last sample (s)."""
        return self.t_end - self.t_start

    @property
    def object_recorded(self) -> npt.NDArray[np.bool_]:
        """Per sample: the object's pose was recorded (finite)."""
        p_ok = np.isfinite(self.p_object).all(axis=1)
        recorded = p_ok & np.isfinite(self.quat_object).all(axis=1)
        return np.asarray(recorded, dtype=bool)

    def index_at(self, t: float) -> int:
        """The sample shown at loop time ``t``: the last one at or before ``t``.

        Before the first sample it is the first, after the last the last; NaN
        raises ``ValueError``.
        """
        t = float(t)
        if math.isnan(t):
            raise ValueError("replay time must be a number, got NaN")
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        return min(max(i, 0), len(self) - 1)

    def label(self) -> str:
        """A short description: trial id, task/goal, condition, outcome."""
        tr = self.trial
        parts = [f"trial {self.trial_id}: {self.task}/{self.goal}"]
        if tr.get("alpha_mode") is not None and tr.get("alpha_initial") is not None:
            parts.append(f"{tr['alpha_mode']} α {float(tr['alpha_initial']):.2f}")
        if tr.get("alpha_cap") not in (None, "none"):
            parts.append(str(tr["alpha_cap"]))
        if tr.get("goal_source") not in (None, "known"):
            parts.append(f"goal {tr['goal_source']}")
        if tr.get("step"):
            parts.append(str(tr["step"]))
        if tr.get("status") is not None:
            parts.append(str(tr["status"]))
        if tr.get("grasp_success") is not None:
            parts.append("grasped" if _truthy(tr["grasp_success"]) else "not grasped")
        return " · ".join(parts)


def _truthy(v: Any) -> bool:
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "t", "yes")
    return bool(v)


def _clean(v: Any) -> Any:
    """A table value as plain Python: NaN and pandas' NA become None, numpy scalars Python."""
    if v is None:
        return None
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and math.isnan(v):
        return None
    try:
        import pandas as pd  # noqa: PLC0415

        if v is pd.NA or v is pd.NaT:
            return None
    except ImportError:  # pragma: no cover - pandas is a dependency
        pass
    return v


def _floats(values: Iterable[Any]) -> FloatArray:
    return np.array([math.nan if v is None else float(v) for v in values], dtype=float)


def recording_from_columns(
    trial_id: int,
    trial: Mapping[str, Any],
    columns: Mapping[str, Any],
    *,
    source: str,
) -> TrialRecording:
    """A :class:`TrialRecording` from the trial's row and its samples' columns (name -> values).

    The samples may come in any order (they are sorted by tick); the required
    columns must all be there and the joint angles and times finite.
    """
    absent = [c for c in REQUIRED_SAMPLE_COLUMNS if c not in columns]
    if absent:
        raise ReplayError(
            f"trial {trial_id} in {source}: the samples have no column(s) {', '.join(absent)}"
            " (the arm's joint angles and the loop time are needed to replay)"
        )
    tick = np.asarray([int(v) for v in columns["tick"]], dtype=np.int64)
    n = tick.size
    if n == 0:
        raise ReplayError(f"trial {trial_id} in {source} has no samples: nothing to replay")
    order = np.argsort(tick, kind="stable")
    missing = tuple(c for c in OPTIONAL_SAMPLE_COLUMNS if c not in columns)

    def col(name: str, default: float = math.nan) -> FloatArray:
        if name not in columns:
            return np.full(n, default)
        return _floats(_clean(v) for v in columns[name])[order]

    def vec(names: Iterable[str], default: float = math.nan) -> FloatArray:
        return np.stack([col(c, default) for c in names], axis=1)

    t = col("t")
    q = vec(f"q{i}" for i in range(1, 8))
    bad = ~(np.isfinite(t) & np.isfinite(q).all(axis=1))
    if bad.any():
        first = int(tick[order][np.flatnonzero(bad)[0]])
        raise ReplayError(
            f"trial {trial_id} in {source}: {int(bad.sum())} sample(s) lack the loop time or "
            f"a joint angle (first at tick {first}): the arm cannot be replayed from them"
        )
    if n > 1 and not (np.diff(t) > 0).all():
        raise ReplayError(f"trial {trial_id} in {source}: the samples' times do not increase")
    alpha = col("alpha")
    alpha_used = col("alpha_used") if "alpha_used" in columns else alpha.copy()
    # Samples recorded before alpha_used was: the requested alpha is the one that ran.
    alpha_used = np.where(np.isnan(alpha_used), alpha, alpha_used)
    quat = vec((f"quat_tcp_{c}" for c in "wxyz"), math.nan)
    phases: tuple[str, ...]
    if "grasp_phase" in columns:
        raw = [_clean(v) for v in columns["grasp_phase"]]
        phases = tuple(str(raw[i]) if raw[i] is not None else "" for i in order)
    else:
        phases = ("",) * n
    if "before_start" in columns:
        raw_b = [_clean(v) for v in columns["before_start"]]
        before = np.array([_truthy(raw_b[i]) if raw_b[i] is not None else False for i in order])
    else:
        before = np.zeros(n, dtype=bool)
    return TrialRecording(
        trial_id=int(trial_id),
        trial={k: _clean(v) for k, v in trial.items()},
        source=source,
        tick=tick[order],
        t=t,
        q=q,
        gripper_opening=col("gripper_opening"),
        p_tcp=vec(("p_tcp_x", "p_tcp_y", "p_tcp_z")),
        quat_tcp=quat,
        alpha=alpha,
        alpha_used=alpha_used,
        theta_d=col("theta_d"),
        a_user=vec((f"a_user_{c}" for c in "xyz"), 0.0),
        a_robot=vec((f"a_robot_{c}" for c in "xyz"), 0.0),
        a_out=vec((f"a_out_{c}" for c in "xyz"), 0.0),
        grasp_phase=phases,
        before_start=before,
        goal_posterior=vec(f"goal_posterior_{k}" for k in (1, 2, 3)),
        p_object=vec(("object_x", "object_y", "object_z")),
        quat_object=vec(f"object_quat_{c}" for c in "wxyz"),
        missing=missing,
    )


def _check_id(trial_id: Any) -> int:
    if isinstance(trial_id, bool) or not isinstance(trial_id, int | np.integer):
        raise ReplayError(f"a trial id is a whole number, got {trial_id!r}")
    if int(trial_id) < 1:
        raise ReplayError(f"a trial id is a positive number, got {int(trial_id)}")
    return int(trial_id)


# -- the study database --------------------------------------------------------------------


def load_from_database(url: str, trial_id: int) -> TrialRecording:
    """Trial ``trial_id`` from the database at ``url`` (read only; its samples in tick order)."""
    from sqlalchemy import MetaData, Table, inspect, select  # noqa: PLC0415

    from backend.storage.db import make_engine  # noqa: PLC0415

    trial_id = _check_id(trial_id)
    engine = make_engine(url)
    try:
        names = set(inspect(engine).get_table_names())
        if not {"trials", "samples"} <= names:
            raise ReplayError(
                f"{engine.url.render_as_string(hide_password=True)} holds no study "
                "(no trials or samples table)"
            )
        meta = MetaData()
        trials = Table("trials", meta, autoload_with=engine)
        samples = Table("samples", meta, autoload_with=engine)
        source = engine.url.render_as_string(hide_password=True)
        with engine.connect() as conn:
            row = conn.execute(select(trials).where(trials.c.id == trial_id)).mappings().first()
            if row is None:
                last = conn.execute(select(trials.c.id).order_by(trials.c.id.desc())).first()
                known = "no trials at all" if last is None else f"trial ids up to {last[0]}"
                raise ReplayError(f"no trial {trial_id} in {source} ({known})")
            wanted = [
                c for c in (*REQUIRED_SAMPLE_COLUMNS, *OPTIONAL_SAMPLE_COLUMNS) if c in samples.c
            ]
            result = conn.execute(
                select(*(samples.c[c] for c in wanted))
                .where(samples.c.trial_id == trial_id)
                .order_by(samples.c.tick)
            ).all()
        columns = {c: [r[i] for r in result] for i, c in enumerate(wanted)}
        trial = {c: row[c] for c in TRIAL_COLUMNS if c in row}
        return recording_from_columns(trial_id, trial, columns, source=source)
    finally:
        engine.dispose()


# -- an export --------------------------------------------------------------------------------

#: Rows per chunk when a samples.csv is scanned for one trial.
CSV_CHUNK_ROWS: Final = 200_000


class _ExportFiles:
    """The files of an export folder or zip, by base name."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._zip: zipfile.ZipFile | None = None
        self._members: dict[str, str] = {}
        if path.is_dir():
            self._members = {p.name: p.name for p in path.iterdir() if p.is_file()}
        elif path.is_file() and zipfile.is_zipfile(path):
            self._zip = zipfile.ZipFile(path)
            for info in self._zip.infolist():
                if not info.is_dir():
                    self._members.setdefault(info.filename.rsplit("/", 1)[-1], info.filename)
        elif path.exists():
            raise ReplayError(f"{path} is neither an export folder nor a zip file")
        else:
            raise ReplayError(f"{path}: no such export folder or zip file")

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()

    def find(self, table: str) -> tuple[str, str]:
        for fmt in ("parquet", "csv"):
            if f"{table}.{fmt}" in self._members:
                return f"{table}.{fmt}", fmt
        raise ReplayError(f"{self.path}: the export has no {table}.csv (or .parquet)")

    def open(self, name: str) -> Any:
        if self._zip is not None:
            return io.BytesIO(self._zip.read(self._members[name]))
        return self.path / self._members[name]

    def columns(self, name: str, fmt: str) -> list[str]:
        import pandas as pd  # noqa: PLC0415

        if fmt == "parquet":
            import pyarrow.parquet as pq  # type: ignore[import-untyped]  # noqa: PLC0415

            return list(pq.read_schema(self.open(name)).names)
        return list(pd.read_csv(self.open(name), nrows=0).columns)

    def rows_of(self, name: str, fmt: str, key: str, value: int, columns: list[str]) -> Any:
        """The rows of file ``name`` whose ``key`` is ``value`` (a DataFrame of ``columns``)."""
        import pandas as pd  # noqa: PLC0415

        if fmt == "parquet":
            return pd.read_parquet(self.open(name), columns=columns, filters=[(key, "==", value)])
        parts = []
        try:
            for chunk in pd.read_csv(
                self.open(name),
                usecols=columns,
                chunksize=CSV_CHUNK_ROWS,
                dtype={"grasp_phase": str, "goal": str, "task": str},
                low_memory=False,
            ):
                keep = chunk[chunk[key] == value]
                if len(keep):
                    parts.append(keep)
        except (ValueError, pd.errors.ParserError) as exc:
            raise ReplayError(f"{self.path}/{name}: cannot be read as CSV: {exc}") from None
        if not parts:
            return pd.DataFrame(columns=columns)
        return pd.concat(parts, ignore_index=True)


def load_from_export(path: str | os.PathLike[str], trial_id: int) -> TrialRecording:
    """Trial ``trial_id`` from the export at ``path`` (a folder or zip of CSV or Parquet)."""
    trial_id = _check_id(trial_id)
    files = _ExportFiles(Path(path))
    try:
        tname, tfmt = files.find("trials")
        sname, sfmt = files.find("samples")
        tcols = [c for c in files.columns(tname, tfmt) if c in TRIAL_COLUMNS]
        for needed in ("id", "task", "goal"):
            if needed not in tcols:
                raise ReplayError(f"{path}/{tname} has no column {needed}")
        trials = files.rows_of(tname, tfmt, "id", trial_id, tcols)
        if len(trials) == 0:
            raise ReplayError(f"no trial {trial_id} in the export {path}")
        trial = trials.iloc[0].to_dict()
        scols = files.columns(sname, sfmt)
        if "trial_id" not in scols:
            raise ReplayError(f"{path}/{sname} has no column trial_id")
        wanted = [c for c in (*REQUIRED_SAMPLE_COLUMNS, *OPTIONAL_SAMPLE_COLUMNS) if c in scols]
        frame = files.rows_of(sname, sfmt, "trial_id", trial_id, ["trial_id", *wanted])
        columns = {c: frame[c].tolist() for c in wanted}
        absent = [c for c in REQUIRED_SAMPLE_COLUMNS if c not in scols]
        if absent:
            columns = {c: v for c, v in columns.items() if c not in absent}
        return recording_from_columns(trial_id, trial, columns, source=f"export {path}")
    finally:
        files.close()
