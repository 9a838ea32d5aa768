"""Server-side sign-out of dashboard sessions: ``revoked_sessions``.

A dashboard cookie is a signed, stateless token; sign-out stores its nonce here until the cookie's own expiry,
and every request with a cookie checks it, so a copied cookie stops working at sign-out (in every process, and
after a restart). Rows past their ``expires_at`` are pruned at the next sign-out.

Revision ID: 0009_revoked_sessions
Revises: 0008_feature_correlation
Create Date: 2027-01-12
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009_revoked_sessions"
down_revision: str | None = "0008_feature_correlation"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "revoked_sessions",
        sa.Column("nonce", sa.String(length=64), nullable=False),
        sa.Column("key_id", sa.Integer(), nullable=False),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("nonce", name=op.f("pk_revoked_sessions")),
    )
    op.create_index(op.f("ix_revoked_sessions_expires_at"), "revoked_sessions", ["expires_at"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_revoked_sessions_expires_at"), table_name="revoked_sessions")
    op.drop_table("revoked_sessions")
