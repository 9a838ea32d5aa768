"""Tables of the job machinery: calibration jobs and their state (``jobs``), recalibration schedules
(``schedules``) and worker heartbeats (``workers``).

Unlike the result tables, these rows change: a job moves ``queued`` -> ``running`` -> finished, a schedule
is edited, a worker's heartbeat is refreshed.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, get_args

from sqlalchemy import BigInteger, Boolean, CheckConstraint, ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.common import UTCDateTime, utcnow
from service.tables.base import Base, JSONType

#: The states of a job, the one spelling (the table's CHECK, the API's models, the job queue's ACTIVE/FINAL).
JobStatus = Literal["queued", "running", "succeeded", "failed", "skipped"]
JOB_STATUSES: tuple[str, ...] = get_args(JobStatus)


class Job(Base):
    """A durable calibration job (on demand or scheduled) and its state.

    Unlike results, job rows change state: ``queued`` -> ``running`` -> ``succeeded`` / ``failed`` /
    ``skipped``. The calibration a job produced is ``calibration_id`` (a finished, immutable row).
    """

    __tablename__ = "jobs"
    __table_args__ = (
        CheckConstraint(f"status IN ({', '.join(map(repr, JOB_STATUSES))})", name="status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    #: ``calibration`` (on demand) or ``recalibration`` (scheduled: skipped when there are no new runs).
    kind: Mapped[str] = mapped_column(String(20))
    gear_name: Mapped[str] = mapped_column(String(200), index=True)
    status: Mapped[str] = mapped_column(String(20), index=True)
    #: The calibration request as JSON (:class:`service.calibrations.CalibrationRequest` fields).
    request: Mapped[dict[str, Any]] = mapped_column(JSONType)
    calibration_id: Mapped[int | None] = mapped_column(ForeignKey("calibrations.id", ondelete="SET NULL"))
    error: Mapped[str | None] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    #: Progress of a running job: forward-model evaluations so far.
    progress: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    #: The procrastinate job id when the job runs on a worker (PostgreSQL), else NULL (in-process).
    queue_job_id: Mapped[int | None] = mapped_column(BigInteger)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class Schedule(Base):
    """A recalibration schedule of one gear: a cron expression (UTC)."""

    __tablename__ = "schedules"

    gear_name: Mapped[str] = mapped_column(String(200), primary_key=True)
    cron: Mapped[str] = mapped_column(String(100))
    enabled: Mapped[bool] = mapped_column(Boolean, default=True)
    #: The calibration request the schedule runs, as JSON (default: the default request of the gear).
    request: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_enqueued_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class Worker(Base):
    """Heartbeats of job workers (for ``/health``: worker seen recently)."""

    __tablename__ = "workers"

    name: Mapped[str] = mapped_column(String(200), primary_key=True)
    seen_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
