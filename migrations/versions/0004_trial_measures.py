"""Trial measures as the paper means them.

Trials gain alpha at the start, its minimum, maximum and final value, whether
its range was perceptible (at least 0.2), the path length up to the grasp, and
the robot's verdict after the gripper's first closing beside the held-and-rose
one. The meaning of ``alpha_changes`` changes from changed samples to changes
as a person makes them (a run of changed samples with pauses of at most 0.5 s
is one change), and a constant alpha gets ``alpha_std`` exactly 0 and
``alpha_mean`` exactly the constant.

Rows already there are filled from their samples (the rules of
``backend.storage.measures``, repeated here so the migration stays as it was
written): every new measure but ``grasp_success_first_close``, which the
samples cannot tell (it stays NULL); ``alpha_changes`` is recounted, and
``alpha_mean``/``alpha_std`` set exactly for a constant alpha. Samples marked
``before_start`` (where that column exists) are left out. Trials without
samples keep NULL. The downgrade drops the columns; the recounted
``alpha_changes`` stay as they are.

Revision ID: 0004
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TRIAL_COLUMNS = (
    ("alpha_start", sa.Double()),
    ("alpha_min", sa.Double()),
    ("alpha_max", sa.Double()),
    ("alpha_final", sa.Double()),
    ("alpha_perceptible_change", sa.Boolean()),
    ("path_length_to_grasp_m", sa.Double()),
    ("grasp_success_first_close", sa.Boolean()),
)
_CHANGE_PAUSE_S = 0.5
_PERCEPTIBLE_RANGE = 0.2
_RANGE_TOLERANCE = 1e-9
_CHUNK_ROWS = 20_000


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _measures(rows: Any) -> dict[str, Any] | None:
    """The filled-in measures of one trial from its samples (t, alpha, x, y, z, phase)."""
    n = 0
    path_to_grasp = 0.0
    grasp_started = False
    prev_p: tuple[float, float, float] | None = None
    prev_alpha: float | None = None
    last_change_t: float | None = None
    changes = 0
    start = final = None
    lo, hi = math.inf, -math.inf
    for t, alpha, x, y, z, phase in rows:
        p = (_finite(x), _finite(y), _finite(z))
        if phase != "idle":
            grasp_started = True
        if prev_p is not None and not grasp_started and None not in p and None not in prev_p:
            path_to_grasp += math.dist(p, prev_p)  # type: ignore[arg-type]
        prev_p = p  # type: ignore[assignment]
        a = _finite(alpha)
        if n and a != prev_alpha:
            tc = float(t) if t is not None else math.nan
            if last_change_t is None or not tc - last_change_t <= _CHANGE_PAUSE_S:
                changes += 1
            last_change_t = tc
        prev_alpha = a
        n += 1
        if a is not None:
            start = a if start is None else start
            final = a
            lo, hi = min(lo, a), max(hi, a)
    if not n:
        return None
    return {
        "alpha_changes": changes,
        "alpha_start": start,
        "alpha_final": final,
        "alpha_min": None if start is None else lo,
        "alpha_max": None if start is None else hi,
        "alpha_perceptible_change": (
            None if start is None else hi - lo >= _PERCEPTIBLE_RANGE - _RANGE_TOLERANCE
        ),
        "path_length_to_grasp_m": path_to_grasp,
        "constant": start is not None and lo == hi,
    }


def _fill(conn: sa.Connection) -> None:
    trials = sa.table(
        "trials",
        *(
            sa.column(c)
            for c in ("id", "alpha_changes", "alpha_mean", "alpha_std", *dict(_TRIAL_COLUMNS))
        ),
    )
    samples = sa.table(
        "samples",
        *(
            sa.column(c)
            for c in ("trial_id", "tick", "t", "alpha", "p_tcp_x", "p_tcp_y", "p_tcp_z")
        ),
        sa.column("grasp_phase"),
    )
    # Ticks recorded before a trial started (the dial live once armed: ``before_start``,
    # when the database has that column) are not part of the trial's measures.
    proper = (
        sa.column("before_start") == sa.false()
        if "before_start" in {c["name"] for c in sa.inspect(conn).get_columns("samples")}
        else sa.true()
    )
    ids = [int(i) for i in conn.scalars(sa.select(samples.c.trial_id).distinct())]
    for trial_id in sorted(ids):
        stmt = (
            sa.select(
                samples.c.t,
                samples.c.alpha,
                samples.c.p_tcp_x,
                samples.c.p_tcp_y,
                samples.c.p_tcp_z,
                samples.c.grasp_phase,
            )
            .where(samples.c.trial_id == trial_id, proper)
            .order_by(samples.c.tick)
            .execution_options(yield_per=_CHUNK_ROWS)
        )
        result = conn.execute(stmt)
        values = _measures(row for part in result.partitions() for row in part)
        if values is None:
            continue
        if values.pop("constant"):
            values["alpha_mean"] = values["alpha_min"]
            values["alpha_std"] = 0.0
        conn.execute(sa.update(trials).where(trials.c.id == trial_id).values(**values))


def upgrade() -> None:
    """Add the measures' columns to trials and fill them from the samples."""
    with op.batch_alter_table("trials") as batch:
        for name, type_ in _TRIAL_COLUMNS:
            batch.add_column(sa.Column(name, type_, nullable=True))
    _fill(op.get_bind())


def downgrade() -> None:
    """Drop the measures' columns (``alpha_changes`` keeps its recounted values)."""
    with op.batch_alter_table("trials") as batch:
        for name, _ in reversed(_TRIAL_COLUMNS):
            batch.drop_column(name)
