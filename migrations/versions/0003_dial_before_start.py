"""Samples gain ``before_start``: ticks after a trial was armed and before it started.

From the moment a trial is armed the participant's dial is live and recorded
while the arm holds still; those ticks are stored with the trial, numbered
-n..-1 before the trial proper's tick 0, and marked ``before_start``. Existing
samples are all of trials proper (false).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add ``samples.before_start`` (false for every existing sample)."""
    with op.batch_alter_table("samples") as batch:
        batch.add_column(
            sa.Column("before_start", sa.Boolean(), nullable=False, server_default=sa.false())
        )


def downgrade() -> None:
    """Drop ``samples.before_start`` (the pre-start samples stay, unmarked but tick < 0)."""
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("before_start")
