"""Run exclusion: ``runs.excluded_at``, ``excluded_by``, ``exclusion_reason`` and ``exclusion_log``.

A run marked excluded is kept (its samples, features and the calibrations that used it are unchanged) but is
not selected by new calibrations. ``exclusion_log`` holds every exclude / include event (who, when, why) as a
JSON list; the three other columns are the current state (all NULL: included).

Revision ID: 0006_run_exclusion
Revises: 0005_gear_versions
Create Date: 2026-12-16
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision: str = "0006_run_exclusion"
down_revision: str | None = "0005_gear_versions"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("excluded_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("excluded_by", sa.String(length=200), nullable=True))
        batch.add_column(sa.Column("exclusion_reason", sa.Text(), nullable=True))
        batch.add_column(sa.Column("exclusion_log", sa.JSON().with_variant(JSONB(), "postgresql"), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("exclusion_log")
        batch.drop_column("exclusion_reason")
        batch.drop_column("excluded_by")
        batch.drop_column("excluded_at")
