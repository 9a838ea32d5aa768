"""Initial schema: tables ``gears``, ``runs``, ``raw_samples`` and ``features``.

Revision ID: 0001
Revises:
Create Date: 2025-12-14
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

JSONType = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "gears",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("content", sa.Text(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_gears")),
        sa.UniqueConstraint("sha256", name=op.f("uq_gears_sha256")),
    )
    op.create_index(op.f("ix_gears_name"), "gears", ["name"], unique=False)

    op.create_table(
        "runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("gear_id", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(length=200), nullable=True),
        sa.Column("strut_outer_length", sa.Double(), nullable=False),
        sa.Column("speed", sa.Double(), nullable=False),
        sa.Column("load", sa.Double(), nullable=False),
        sa.Column("p_l", sa.Double(), nullable=False),
        sa.Column("p_r", sa.Double(), nullable=False),
        sa.Column("z_m", sa.Double(), nullable=False),
        sa.Column("quantity", sa.String(length=20), nullable=False),
        sa.Column("unit", sa.String(length=40), nullable=False),
        sa.Column("si_scale", sa.Double(), nullable=False),
        sa.Column("sampling_rate", sa.Double(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("duration", sa.Double(), nullable=False),
        sa.Column("start_time", sa.DateTime(timezone=True), nullable=True),
        sa.Column("operator", sa.String(length=200), nullable=True),
        sa.Column("notes", sa.Text(), nullable=True),
        sa.Column("source_filename", sa.String(length=500), nullable=False),
        sa.Column("source_format", sa.String(length=20), nullable=False),
        sa.Column("source_sha256", sa.String(length=64), nullable=False),
        sa.Column("source_size", sa.BigInteger(), nullable=False),
        sa.Column("record_number", sa.Integer(), nullable=False),
        sa.Column("record_node", sa.Integer(), nullable=True),
        sa.Column("record_direction", sa.Integer(), nullable=True),
        sa.Column("metadata_sha256", sa.String(length=64), nullable=False),
        sa.Column("metadata", JSONType, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("strut_outer_length > 0", name=op.f("ck_runs_strut_outer_length_positive")),
        sa.CheckConstraint("speed > 0", name=op.f("ck_runs_speed_positive")),
        sa.CheckConstraint("sampling_rate > 0", name=op.f("ck_runs_sampling_rate_positive")),
        sa.CheckConstraint("z_m > 0", name=op.f("ck_runs_z_m_positive")),
        sa.CheckConstraint("load > 0", name=op.f("ck_runs_load_positive")),
        sa.CheckConstraint("p_l > 0 AND p_r > 0", name=op.f("ck_runs_pressures_positive")),
        sa.CheckConstraint("si_scale > 0", name=op.f("ck_runs_si_scale_positive")),
        sa.CheckConstraint("quantity IN ('velocity', 'displacement', 'acceleration')",
                           name=op.f("ck_runs_quantity_known")),
        sa.ForeignKeyConstraint(["gear_id"], ["gears.id"], name=op.f("fk_runs_gear_id_gears"), ondelete="RESTRICT"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_runs")),
        sa.UniqueConstraint("source_sha256", "metadata_sha256", name="uq_runs_source_metadata"),
    )
    op.create_index("ix_runs_condition", "runs", ["gear_id", "strut_outer_length", "speed"], unique=False)
    op.create_index(op.f("ix_runs_source_sha256"), "runs", ["source_sha256"], unique=False)

    op.create_table(
        "raw_samples",
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("dtype", sa.String(length=10), nullable=False),
        sa.Column("byte_order", sa.String(length=10), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.CheckConstraint("n_samples > 0", name=op.f("ck_raw_samples_n_samples_positive")),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_raw_samples_run_id_runs"), ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("run_id", name=op.f("pk_raw_samples")),
    )

    op.create_table(
        "features",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("algorithm_version", sa.String(length=50), nullable=False),
        sa.Column("params", JSONType, nullable=False),
        sa.Column("params_sha256", sa.String(length=64), nullable=False),
        sa.Column("frequency_hz", sa.Double(), nullable=False),
        sa.Column("frequency_std", sa.Double(), nullable=True),
        sa.Column("amplitude", sa.Double(), nullable=False),
        sa.Column("amplitude_std", sa.Double(), nullable=True),
        sa.Column("zeta", sa.Double(), nullable=True),
        sa.Column("zeta_std", sa.Double(), nullable=True),
        sa.Column("resolved", sa.Boolean(), nullable=False),
        sa.Column("flags", JSONType, nullable=False),
        sa.Column("n_segments", sa.Integer(), nullable=False),
        sa.Column("psd_n", sa.Integer(), nullable=False),
        sa.Column("psd_freq", sa.LargeBinary(), nullable=False),
        sa.Column("psd", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_features_run_id_runs"), ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_features")),
        sa.UniqueConstraint("run_id", "algorithm_version", "params_sha256", name="uq_features_run_algorithm"),
    )
    op.create_index(op.f("ix_features_run_id"), "features", ["run_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_features_run_id"), table_name="features")
    op.drop_table("features")
    op.drop_table("raw_samples")
    op.drop_index(op.f("ix_runs_source_sha256"), table_name="runs")
    op.drop_index("ix_runs_condition", table_name="runs")
    op.drop_table("runs")
    op.drop_index(op.f("ix_gears_name"), table_name="gears")
    op.drop_table("gears")
