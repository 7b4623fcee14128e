"""Samples gain the TCP velocity the robot measured (``v_measured_x/y/z``, m/s, base frame).

Until now a sample recorded what the arm was told (``v_sent``) but not how it
moved; the measured velocity shows the real motion (during a grasp too). The
columns are appended (``ALTER TABLE ... ADD COLUMN``, no table rebuild, so an
upgrade is quick on a large ``samples`` table); samples recorded before have
NULL there. The downgrade drops them (on SQLite in batch mode: a table rebuild).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_COLUMNS = ("v_measured_x", "v_measured_y", "v_measured_z")


def upgrade() -> None:
    """Append the three nullable float columns to ``samples``."""
    for name in _COLUMNS:
        op.add_column("samples", sa.Column(name, sa.Double(), nullable=True))


def downgrade() -> None:
    """Drop them again."""
    with op.batch_alter_table("samples") as batch:
        for name in reversed(_COLUMNS):
            batch.drop_column(name)
