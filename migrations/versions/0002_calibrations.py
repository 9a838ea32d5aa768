"""Calibrations and the runs they used: tables ``calibrations`` and ``calibration_runs``.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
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

JSONType = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "calibrations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("gear_id", sa.Integer(), nullable=False),
        sa.Column("gear_name", sa.String(length=200), nullable=False),
        sa.Column("gear_sha256", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("variant", sa.String(length=20), nullable=False),
        sa.Column("varied", JSONType, nullable=False),
        sa.Column("method", sa.String(length=80), nullable=False),
        sa.Column("posterior", sa.Boolean(), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=False),
        sa.Column("feature_algorithm", sa.String(length=50), nullable=False),
        sa.Column("options", JSONType, nullable=False),
        sa.Column("inputs_sha256", sa.String(length=64), nullable=False),
        sa.Column("parameters", JSONType, nullable=False),
        sa.Column("chisqr", sa.Double(), nullable=True),
        sa.Column("redchi", sa.Double(), nullable=True),
        sa.Column("aic", sa.Double(), nullable=True),
        sa.Column("bic", sa.Double(), nullable=True),
        sa.Column("nfev", sa.Integer(), nullable=True),
        sa.Column("result", JSONType, nullable=False),
        sa.Column("warnings", JSONType, nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("code_version", sa.String(length=40), nullable=False),
        sa.Column("wall_time", sa.Double(), nullable=False),
        sa.Column("trigger", sa.String(length=40), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("status IN ('succeeded', 'failed', 'skipped')", name=op.f("ck_calibrations_status")),
        sa.ForeignKeyConstraint(["gear_id"], ["gears.id"], name=op.f("fk_calibrations_gear_id_gears"),
                                ondelete="RESTRICT"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibrations")),
    )
    op.create_index(op.f("ix_calibrations_gear_id"), "calibrations", ["gear_id"], unique=False)
    op.create_index(op.f("ix_calibrations_inputs_sha256"), "calibrations", ["inputs_sha256"], unique=False)
    op.create_index("ix_calibrations_gear_status", "calibrations", ["gear_name", "status", "id"], unique=False)
    op.create_table(
        "calibration_runs",
        sa.Column("calibration_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("features_id", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["calibration_id"], ["calibrations.id"],
                                name=op.f("fk_calibration_runs_calibration_id_calibrations"), ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["features_id"], ["features.id"],
                                name=op.f("fk_calibration_runs_features_id_features"), ondelete="RESTRICT"),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_calibration_runs_run_id_runs"),
                                ondelete="RESTRICT"),
        sa.PrimaryKeyConstraint("calibration_id", "run_id", name=op.f("pk_calibration_runs")),
    )


def downgrade() -> None:
    op.drop_table("calibration_runs")
    op.drop_index("ix_calibrations_gear_status", table_name="calibrations")
    op.drop_index(op.f("ix_calibrations_inputs_sha256"), table_name="calibrations")
    op.drop_index(op.f("ix_calibrations_gear_id"), table_name="calibrations")
    op.drop_table("calibrations")
