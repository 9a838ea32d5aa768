"""Tables of the finished calibrations (``calibrations``) and of the runs each one used (``calibration_runs``).

A calibration row is written once, complete, when its fit has ended; the runs it used are referenced by id
with the feature row each contributed.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, get_args

from sqlalchemy import Boolean, CheckConstraint, Double, ForeignKey, Index, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column, relationship

from service.common import UTCDateTime, utcnow
from service.tables.base import Base, JSONType

#: The outcomes of a calibration, the one spelling (the table's CHECK and the API's models).
CalibrationStatus = Literal["succeeded", "failed", "skipped"]
CALIBRATION_STATUSES: tuple[str, ...] = get_args(CalibrationStatus)


class Calibration(Base):
    """A finished calibration: its inputs, its outputs and its provenance.

    Rows are written once, complete, in one transaction, when the fit has ended (``succeeded``), failed
    (``failed``, with the error) or was not needed (``skipped``: no new runs since the last calibration
    of the gear). Nothing is ever updated: the "latest" calibration of a gear is a query (the newest
    succeeded row), not a flag. A job that dies leaves no row at all.
    """

    __tablename__ = "calibrations"
    __table_args__ = (
        CheckConstraint(f"status IN ({', '.join(map(repr, CALIBRATION_STATUSES))})", name="status"),
        Index("ix_calibrations_gear_status", "gear_name", "status", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    gear_id: Mapped[int] = mapped_column(ForeignKey("gears.id", ondelete="RESTRICT"), index=True)
    #: Gear name and the sha256 of the gear file the runs were measured against.
    gear_name: Mapped[str] = mapped_column(String(200))
    gear_sha256: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(20))
    #: Model variant, varied parameter names (JSON list), method (``least_squares``, ``leastsq``, with
    #: ``differential_evolution +`` for a global start), posterior sampled or not, seed.
    variant: Mapped[str] = mapped_column(String(20))
    varied: Mapped[list[str]] = mapped_column(JSONType)
    method: Mapped[str] = mapped_column(String(80))
    posterior: Mapped[bool] = mapped_column(Boolean)
    seed: Mapped[int] = mapped_column(Integer)
    #: Feature-algorithm version of the features used (``calibration.features.ALGORITHM_VERSION``).
    feature_algorithm: Mapped[str] = mapped_column(String(50))
    #: Other options (start values, bounds, use_zeta) as given.
    options: Mapped[dict[str, Any]] = mapped_column(JSONType)
    #: sha256 of the canonical JSON of all inputs (gear hash, run and feature ids, options) [hex].
    inputs_sha256: Mapped[str] = mapped_column(String(64), index=True)
    #: Fitted values {name: {"value", "stderr"}} [SI units] (empty unless succeeded).
    parameters: Mapped[dict[str, Any]] = mapped_column(JSONType)
    chisqr: Mapped[float | None] = mapped_column(Double)
    redchi: Mapped[float | None] = mapped_column(Double)
    aic: Mapped[float | None] = mapped_column(Double)
    bic: Mapped[float | None] = mapped_column(Double)
    nfev: Mapped[int | None] = mapped_column(Integer)
    #: The complete :class:`calibration.fit.CalibrationResult` as JSON (empty unless succeeded).
    result: Mapped[dict[str, Any]] = mapped_column(JSONType)
    #: Warnings of the fit, or the reason for ``failed`` / ``skipped``.
    warnings: Mapped[list[str]] = mapped_column(JSONType)
    error: Mapped[str | None] = mapped_column(Text)
    #: shimmylab version and wall time [s].
    code_version: Mapped[str] = mapped_column(String(40))
    wall_time: Mapped[float] = mapped_column(Double)
    #: Who asked: ``cli``, ``api``, ``schedule`` (with the job id in ``options`` when a job ran it).
    trigger: Mapped[str] = mapped_column(String(40))
    started_at: Mapped[datetime] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    runs: Mapped[list[CalibrationRun]] = relationship(back_populates="calibration", cascade="all, delete-orphan",
                                                      order_by="CalibrationRun.run_id")


class CalibrationRun(Base):
    """Which run (and which of its feature rows) a calibration used."""

    __tablename__ = "calibration_runs"

    calibration_id: Mapped[int] = mapped_column(ForeignKey("calibrations.id", ondelete="CASCADE"),
                                                primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="RESTRICT"), primary_key=True)
    features_id: Mapped[int] = mapped_column(ForeignKey("features.id", ondelete="RESTRICT"))

    calibration: Mapped[Calibration] = relationship(back_populates="runs")
