"""Trials record the assistance options; samples the alpha used and the goal posterior.

Beyond the paper, a protocol can cap alpha to keep theta_d within theta_max (the
agency cap) and let the robot infer the goal among two or three candidates. A
trial records which ran (``alpha_cap``, ``theta_max_rad``, ``goal_source``,
``goal_candidates``, ``goal_threshold``); each sample the alpha Eq. 1 used, whether
the cap bound, the posterior over the candidates and the goal assisted toward.
Every column is appended (``ADD COLUMN``, no table rebuild); older rows get the
defaults (no cap, known goal) or NULL. The downgrade drops them.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _trial_columns() -> list[sa.Column]:  # type: ignore[type-arg]
    return [
        sa.Column("alpha_cap", sa.String(16), nullable=False, server_default="none"),
        sa.Column("theta_max_rad", sa.Double(), nullable=True),
        sa.Column("goal_source", sa.String(16), nullable=False, server_default="known"),
        sa.Column("goal_candidates", sa.String(200), nullable=True),
        sa.Column("goal_threshold", sa.Double(), nullable=True),
    ]


def _sample_columns() -> list[sa.Column]:  # type: ignore[type-arg]
    return [
        sa.Column("alpha_used", sa.Double(), nullable=True),
        sa.Column("alpha_capped", sa.Boolean(), nullable=False, server_default=sa.false()),
        sa.Column("goal_posterior_1", sa.Double(), nullable=True),
        sa.Column("goal_posterior_2", sa.Double(), nullable=True),
        sa.Column("goal_posterior_3", sa.Double(), nullable=True),
        sa.Column("goal_inferred", sa.Integer(), nullable=True),
    ]


def upgrade() -> None:
    """Append the trials' and the samples' new columns."""
    for column in _trial_columns():
        op.add_column("trials", column)
    for column in _sample_columns():
        op.add_column("samples", column)


def downgrade() -> None:
    """Drop them again (on SQLite in batch mode: a table rebuild)."""
    with op.batch_alter_table("samples") as batch:
        for column in reversed(_sample_columns()):
            batch.drop_column(column.name)
    with op.batch_alter_table("trials") as batch:
        for column in reversed(_trial_columns()):
            batch.drop_column(column.name)
