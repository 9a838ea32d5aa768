"""Correlation of a run's features: ``runs.feature_correlation``.

The delete-one-segment replicates of every feature of every channel of a run, taken on the same segments,
give the correlation of the run's features (``calibration.channels.feature_correlation``); the calibration's
standard errors carry it (sandwich estimator). Stored as JSON ``{"slots": ["1:frequency", ...,
"2:bending.zeta"], "matrix": [[...]]}`` (channel number : feature; null where unknown). Runs stored before
this revision keep NULL: their features are taken as independent, as before (ingestion de-duplicates by
the file's sha256, so to give such a run a correlation, delete it and ingest its file again).

Revision ID: 0008_feature_correlation
Revises: 0007_run_channels
Create Date: 2026-12-16
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision: str = "0008_feature_correlation"
down_revision: str | None = "0007_run_channels"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("feature_correlation", sa.JSON().with_variant(JSONB(), "postgresql"),
                                   nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("feature_correlation")
