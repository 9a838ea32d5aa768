"""Runs with channels: table ``run_channels``; every existing run becomes a run with one lateral channel.

Each existing run gets one channel: number 1, role ``lateral``, position ``runs.z_m``, ``primary`` true (its
samples stay in ``raw_samples``, its main features in ``features``: nothing is moved, so nothing can be lost,
and ``calibration_runs.features_id`` stays valid), the run's record number, node, direction, quantity, unit
and SI factor, the samples' dtype, count and sha256, and as ``features`` a copy of the run's newest
``features`` row (``main``) with the bending features marked not computed (no spectrum is computed inside a
migration). Downgrade drops the table (the runs keep everything they had before).

The revision id is named so that it can be re-chained after other branches' migrations: only
``down_revision`` needs to change.

Revision ID: 0007_run_channels
Revises: 0006_run_exclusion
Create Date: 2026-12-16
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision: str = "0007_run_channels"
down_revision: str | None = "0006_run_exclusion"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: Reason stored for the bending features of runs that predate channels.
NOT_COMPUTED = "not computed (run stored before channels, migration 0007)"
_JSON = sa.JSON().with_variant(JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "run_channels",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("role", sa.String(length=20), nullable=False),
        sa.Column("position", sa.Double(), nullable=True),
        sa.Column("primary", sa.Boolean(), nullable=False),
        sa.Column("record_number", sa.Integer(), nullable=False),
        sa.Column("record_node", sa.Integer(), nullable=True),
        sa.Column("record_direction", sa.Integer(), nullable=True),
        sa.Column("quantity", sa.String(length=20), nullable=False),
        sa.Column("unit", sa.String(length=40), nullable=False),
        sa.Column("si_scale", sa.Double(), nullable=False),
        sa.Column("n_samples", sa.Integer(), nullable=False),
        sa.Column("dtype", sa.String(length=10), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=True),
        sa.Column("features", _JSON, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("role IN ('lateral', 'torsion', 'other')", name=op.f("ck_run_channels_role_known")),
        sa.CheckConstraint("quantity IN ('velocity', 'displacement', 'acceleration')",
                           name=op.f("ck_run_channels_quantity_known")),
        sa.CheckConstraint("si_scale > 0", name=op.f("ck_run_channels_si_scale_positive")),
        sa.CheckConstraint("n_samples > 0", name=op.f("ck_run_channels_n_samples_positive")),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_run_channels_run_id_runs"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_run_channels")),
        sa.UniqueConstraint("run_id", "number", name="uq_run_channels_run_number"),
    )
    op.create_index(op.f("ix_run_channels_run_id"), "run_channels", ["run_id"], unique=False)
    _backfill()


def _num(x: Any) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _backfill() -> None:
    """One lateral channel per existing run (see the module docstring)."""
    bind = op.get_bind()
    runs = sa.table("runs", sa.column("id"), sa.column("z_m"), sa.column("record_number"),
                    sa.column("record_node"), sa.column("record_direction"), sa.column("quantity"),
                    sa.column("unit"), sa.column("si_scale"))
    raw = sa.table("raw_samples", sa.column("run_id"), sa.column("dtype"), sa.column("n_samples"),
                   sa.column("sha256"))
    feats = sa.table("features", sa.column("id"), sa.column("run_id"), sa.column("algorithm_version"),
                     sa.column("frequency_hz"), sa.column("frequency_std"), sa.column("amplitude"),
                     sa.column("amplitude_std"), sa.column("zeta"), sa.column("zeta_std"), sa.column("resolved"),
                     sa.column("flags", _JSON), sa.column("n_segments"))
    newest = {row.run_id: row for row in bind.execute(sa.select(feats).order_by(feats.c.id))}
    rows = []
    now = datetime.now(UTC)
    query = sa.select(runs, raw.c.dtype, raw.c.n_samples, raw.c.sha256).join(raw, raw.c.run_id == runs.c.id)
    for run in bind.execute(query.order_by(runs.c.id)):
        f = newest.get(run.id)
        main = None if f is None else {
            "features_id": f.id, "algorithm_version": f.algorithm_version,
            "frequency_hz": _num(f.frequency_hz), "frequency_std": _num(f.frequency_std),
            "amplitude": _num(f.amplitude), "amplitude_std": _num(f.amplitude_std),
            "zeta": _num(f.zeta), "zeta_std": _num(f.zeta_std), "resolved": bool(f.resolved),
            "flags": list(f.flags or []), "n_segments": int(f.n_segments)}
        flags = list(main["flags"] if main else []) + ["bending_unavailable"]
        rows.append({
            "run_id": run.id, "number": 1, "role": "lateral", "position": float(run.z_m), "primary": True,
            "record_number": run.record_number, "record_node": run.record_node,
            "record_direction": run.record_direction, "quantity": run.quantity, "unit": run.unit,
            "si_scale": float(run.si_scale), "n_samples": int(run.n_samples), "dtype": run.dtype,
            "sha256": run.sha256, "data": None, "created_at": now,
            "features": {"main": main, "bending": {"available": False, "reason": NOT_COMPUTED,
                                                   "flags": ["bending_unavailable"]},
                         "flags": flags},
        })
    if rows:
        target = sa.table("run_channels", *(sa.column(k) for k in rows[0] if k not in ("features", "created_at",
                                                                                       "data")),
                          sa.column("data", sa.LargeBinary()), sa.column("features", _JSON),
                          sa.column("created_at", sa.DateTime(timezone=True)))
        op.bulk_insert(target, rows)


def downgrade() -> None:
    op.drop_index(op.f("ix_run_channels_run_id"), table_name="run_channels")
    op.drop_table("run_channels")
