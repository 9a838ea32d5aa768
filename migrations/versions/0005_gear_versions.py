"""Gear registry: ``gears.version`` (1, 2, ... per name, unique with the name) and ``gears.source``.

Existing rows are numbered per name in the order they were stored (by id), so a database that already holds
edited gear files gets versions 1..N for them.

The revision id is named (not a bare number) so that it can be re-chained after migrations of other
branches: only ``down_revision`` needs to change.

Revision ID: 0005_gear_versions
Revises: 0004
Create Date: 2026-12-20
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005_gear_versions"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("gears") as batch:
        batch.add_column(sa.Column("version", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("source", sa.String(length=200), nullable=True))
    op.execute("UPDATE gears SET version = (SELECT COUNT(*) FROM gears AS g2 "
                "WHERE g2.name = gears.name AND g2.id <= gears.id)")
    with op.batch_alter_table("gears") as batch:
        batch.alter_column("version", existing_type=sa.Integer(), nullable=False)
        batch.create_unique_constraint(op.f("uq_gears_name_version"), ["name", "version"])
        batch.create_check_constraint(op.f("ck_gears_version_positive"), "version >= 1")


def downgrade() -> None:
    with op.batch_alter_table("gears") as batch:
        batch.drop_constraint(op.f("ck_gears_version_positive"), type_="check")
        batch.drop_constraint(op.f("uq_gears_name_version"), type_="unique")
        batch.drop_column("source")
        batch.drop_column("version")
