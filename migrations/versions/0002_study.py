"""The study: participants (with their drawn plans), sessions, survey responses.

Trials gain the plan's coordinates (round, position in the pair, delta,
whether alpha was shown, data collection, attempt) and what the experimenter
confirmed, and their ``session_id`` becomes a foreign key; events gain a
``session_id``. On SQLite the foreign keys need a table rebuild, which
``backend.storage.db.upgrade`` runs with foreign-key enforcement off and a
``foreign_key_check`` before it commits (SQLite's documented procedure), so
no sample is cascaded away.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_JSON = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
_TRIAL_COLUMNS = (
    ("round", sa.Integer()),
    ("pair_position", sa.Integer()),
    ("delta", sa.Double()),
    ("alpha_shown", sa.Boolean()),
    ("data_collection", sa.Boolean()),
    ("attempt", sa.Integer()),
    ("success_confirmed", sa.Boolean()),
)


def upgrade() -> None:
    """Create participants, sessions and survey_responses; link trials and events."""
    op.create_table(
        "participants",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("code", sa.String(32), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("plan_generator", sa.String(64), nullable=False),
        sa.Column("plan_version", sa.Integer(), nullable=False),
        sa.Column("plan", _JSON, nullable=False),
        sa.Column("notes", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("code", name="uq_participants_code"),
    )
    op.create_table(
        "sessions",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column(
            "participant_id",
            sa.Integer(),
            sa.ForeignKey("participants.id", name="fk_sessions_participant_id"),
            nullable=False,
        ),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("step_index", sa.Integer(), nullable=False),
        sa.Column("stage", sa.String(16), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("trial_id", sa.Integer(), nullable=True),
        sa.Column("proposed_success", sa.Boolean(), nullable=True),
        sa.Column("paused", sa.Boolean(), nullable=False),
        sa.Column("unblinded", sa.Boolean(), nullable=False),
        sa.Column("revision", sa.Integer(), nullable=False),
        sa.Column("tablet_token_sha256", sa.String(64), nullable=True),
        sa.Column("tablet_paired_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint("status IN ('active', 'completed')", name="ck_sessions_status"),
    )
    op.create_index("ix_sessions_participant_id", "sessions", ["participant_id"])

    with op.batch_alter_table("trials") as batch:
        for name, type_ in _TRIAL_COLUMNS:
            batch.add_column(sa.Column(name, type_, nullable=True))
        batch.create_foreign_key("fk_trials_session_id", "sessions", ["session_id"], ["id"])
    with op.batch_alter_table("events") as batch:
        batch.add_column(sa.Column("session_id", sa.Integer(), nullable=True))
        batch.create_foreign_key("fk_events_session_id", "sessions", ["session_id"], ["id"])
        batch.create_index("ix_events_session_id", ["session_id", "id"])

    op.create_table(
        "survey_responses",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column(
            "session_id",
            sa.Integer(),
            sa.ForeignKey("sessions.id", name="fk_survey_responses_session_id"),
            nullable=False,
        ),
        sa.Column("step", sa.String(64), nullable=False),
        sa.Column("round", sa.Integer(), nullable=True),
        sa.Column(
            "trial_id",
            sa.Integer(),
            sa.ForeignKey("trials.id", name="fk_survey_responses_trial_id"),
            nullable=True,
        ),
        sa.Column("instrument", sa.String(32), nullable=False),
        sa.Column("instrument_hash", sa.String(16), nullable=False),
        sa.Column("item", sa.String(32), nullable=False),
        sa.Column("item_position", sa.Integer(), nullable=False),
        sa.Column("raw", sa.String(64), nullable=False),
        sa.Column("score", sa.Double(), nullable=True),
        sa.Column("answered_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("session_id", "step", "item", name="uq_survey_responses_item"),
    )
    op.create_index("ix_survey_responses_session_id", "survey_responses", ["session_id", "id"])


def downgrade() -> None:
    """Undo ``upgrade`` (the study's tables and columns are dropped)."""
    op.drop_table("survey_responses")
    with op.batch_alter_table("events") as batch:
        batch.drop_index("ix_events_session_id")
        batch.drop_constraint("fk_events_session_id", type_="foreignkey")
        batch.drop_column("session_id")
    with op.batch_alter_table("trials") as batch:
        batch.drop_constraint("fk_trials_session_id", type_="foreignkey")
        for name, _ in reversed(_TRIAL_COLUMNS):
            batch.drop_column(name)
    op.drop_index("ix_sessions_participant_id", table_name="sessions")
    op.drop_table("sessions")
    op.drop_table("participants")
