"""Initial schema: trials, samples (one row per control tick), events.

Revision ID: 0001
Revises:
Create Date: 2026-05-09
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_JSON = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
_SAMPLE_FLOATS_1 = ("t", "alpha", "joy_x", "joy_y", "joy_twist")
_SAMPLE_VECTORS = ("a_user", "a_robot", "a_out", "v_sent")


def _floats(*names: str) -> list[sa.Column]:
    return [sa.Column(name, sa.Double(), nullable=True) for name in names]


def upgrade() -> None:
    """Create the three tables and their indexes."""
    op.create_table(
        "trials",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("task", sa.String(64), nullable=False),
        sa.Column("goal", sa.String(64), nullable=False),
        sa.Column("alpha_mode", sa.String(8), nullable=False),
        sa.Column("alpha_initial", sa.Double(), nullable=False),
        sa.Column("control_rate_hz", sa.Double(), nullable=False),
        sa.Column("robot", sa.String(64), nullable=False),
        sa.Column("settings", _JSON, nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=True),
        sa.Column("phase", sa.String(64), nullable=True),
        sa.Column("step", sa.String(64), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("grasp_success", sa.Boolean(), nullable=True),
        sa.Column("duration_s", sa.Double(), nullable=True),
        sa.Column("path_length_m", sa.Double(), nullable=True),
        sa.Column("alpha_mean", sa.Double(), nullable=True),
        sa.Column("alpha_std", sa.Double(), nullable=True),
        sa.Column("alpha_changes", sa.Integer(), nullable=True),
        sa.Column("theta_d_mean_rad", sa.Double(), nullable=True),
        sa.Column("samples_count", sa.Integer(), nullable=True),
        sa.CheckConstraint(
            "status IN ('running', 'ok', 'aborted', 'interrupted')", name="ck_trials_status"
        ),
        sa.CheckConstraint("alpha_mode IN ('fixed', 'dial')", name="ck_trials_alpha_mode"),
    )
    op.create_index("ix_trials_status", "trials", ["status"])
    op.create_index("ix_trials_started_at", "trials", ["started_at"])
    op.create_index("ix_trials_session_id", "trials", ["session_id"])

    op.create_table(
        "samples",
        sa.Column(
            "trial_id",
            sa.Integer(),
            sa.ForeignKey("trials.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column("tick", sa.Integer(), primary_key=True, autoincrement=False),
        *_floats(*_SAMPLE_FLOATS_1),
        sa.Column("grasp_button", sa.Boolean(), nullable=False),
        *_floats("input_age"),
        *_floats(*(f"{v}_{axis}" for v in _SAMPLE_VECTORS for axis in "xyz")),
        *_floats("theta_d"),
        *_floats("p_tcp_x", "p_tcp_y", "p_tcp_z"),
        *_floats("quat_tcp_w", "quat_tcp_x", "quat_tcp_y", "quat_tcp_z"),
        *_floats(*(f"q{i}" for i in range(1, 8))),
        *_floats(*(f"dq{i}" for i in range(1, 8))),
        *_floats("gripper_opening"),
        sa.Column("grasp_phase", sa.String(16), nullable=False),
        sa.Column("stale_input", sa.Boolean(), nullable=False),
        sa.Column("speed_limited", sa.Boolean(), nullable=False),
        sa.Column("workspace_limited", sa.Boolean(), nullable=False),
        sa.Column("goal_limited", sa.Boolean(), nullable=False),
        sa.Column("estop", sa.Boolean(), nullable=False),
    )

    op.create_table(
        "events",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column(
            "trial_id",
            sa.Integer(),
            sa.ForeignKey("trials.id", ondelete="CASCADE"),
            nullable=True,
        ),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("t", sa.Double(), nullable=True),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("detail", _JSON, nullable=False),
    )
    op.create_index("ix_events_trial_id", "events", ["trial_id", "id"])
    op.create_index("ix_events_at", "events", ["at"])
    op.create_index("ix_events_kind", "events", ["kind"])


def downgrade() -> None:
    """Drop everything ``upgrade`` made."""
    op.drop_table("events")
    op.drop_table("samples")
    op.drop_table("trials")
