"""Samples gain the task object's pose (``object_x/y/z``, m; ``object_quat_w/x/y/z``, base frame).

A sample recorded the arm (joint angles, TCP, gripper opening) but not the object,
so a replay could not show where the object went (pushed, grasped, lifted,
dropped). A driver that knows the object's pose (the twin) now records it each
tick; one that does not (the real Gen3) leaves the columns NULL. The columns are
appended (``ADD COLUMN``, no table rebuild); samples recorded before have NULL
there. The downgrade drops them (on SQLite in batch mode: a table rebuild).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-21
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_COLUMNS = (
    "object_x",
    "object_y",
    "object_z",
    "object_quat_w",
    "object_quat_x",
    "object_quat_y",
    "object_quat_z",
)


def upgrade() -> None:
    """Append the seven nullable float columns to ``samples``."""
    for name in _COLUMNS:
        op.add_column("samples", sa.Column(name, sa.Double(), nullable=True))


def downgrade() -> None:
    """Drop them again."""
    with op.batch_alter_table("samples") as batch:
        for name in reversed(_COLUMNS):
            batch.drop_column(name)
