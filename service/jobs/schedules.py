"""Recalibration schedules: cron expressions (UTC, croniter) and the tick that defers due recalibrations."""

from __future__ import annotations

import logging
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import Engine, func, select

from service.db import is_sqlite, session_scope
from service.jobs.execute import TRANSIENT
from service.jobs.requests import ACTIVE, Dispatcher, job_payload
from service.tables import Job, Schedule, utcnow

log = logging.getLogger("shimmylab.jobs")


class CronError(ValueError):
    """An invalid cron expression (the message says why)."""


def validate_cron(expression: str) -> str:
    """Check a cron expression (UTC); return it normalised (single spaces).

    Five fields (minute hour day-of-month month day-of-week), optionally a sixth for seconds (as
    procrastinate's periodic tasks), or an alias such as ``@hourly``.

    Raises
    ------
    CronError
        With the reason, e.g. ``minute field: 61 is out of range 0-59``.
    """
    from croniter import croniter

    expr = " ".join(str(expression or "").split())
    if not expr:
        raise CronError("empty cron expression: expected 5 fields, e.g. '0 3 * * *' (03:00 UTC daily)")
    if not expr.startswith("@"):
        n = len(expr.split(" "))
        if n not in (5, 6):
            raise CronError(f"{expr!r} has {n} fields: expected 5 (minute hour day month weekday), "
                            "or 6 with seconds last")
    try:
        croniter(expr, datetime(2026, 1, 1, tzinfo=UTC)).get_next(datetime)
    except Exception as exc:  # croniter's CroniterError family and ValueError/KeyError for bad tokens
        raise CronError(f"{expr!r}: {exc}") from None
    return expr


def cron_previous(expression: str, now: datetime) -> datetime:
    """The latest fire time of ``expression`` at or before ``now`` (UTC)."""
    from croniter import croniter

    return croniter(expression, now + timedelta(microseconds=1)).get_prev(datetime)


def cron_next(expression: str, now: datetime) -> datetime:
    """The first fire time of ``expression`` after ``now`` (UTC)."""
    from croniter import croniter

    return croniter(expression, now).get_next(datetime)


def schedule_summary(row: Schedule, now: datetime | None = None) -> dict[str, Any]:
    """JSON description of a schedule (with its next fire time)."""
    return {"gear": row.gear_name, "cron": row.cron, "enabled": row.enabled, "request": row.request or {},
            "updated_at": row.updated_at, "last_enqueued_at": row.last_enqueued_at,
            "next_run_at": cron_next(row.cron, now or utcnow()) if row.enabled else None}


def schedule_tick(engine: Engine, dispatcher: Dispatcher | None, now: datetime | None = None) -> list[int]:
    """Defer the due recalibrations; return the new job ids.

    A schedule is due when its cron fired after both its last enqueue and its last change (a new schedule
    does not fire for times before it was set). A gear with a recalibration already queued or running gets
    no second one (it fires on the next tick after that one ended). The new job and ``last_enqueued_at`` are
    written in one transaction; on PostgreSQL the schedule rows are locked (``SKIP LOCKED``), so concurrent
    ticks of several workers enqueue once. (A recalibration whose inputs have not changed since the last
    success or failure records ``skipped`` without fitting: :func:`service.calibrations.run_calibration`.)
    """
    now = now or utcnow()
    created: list[tuple[int, str]] = []
    with session_scope(engine, write=True) as session:
        q = select(Schedule).where(Schedule.enabled.is_(True)).order_by(Schedule.gear_name)
        for sch in session.scalars(q if is_sqlite(engine) else q.with_for_update(skip_locked=True)).all():
            try:
                fired = cron_previous(sch.cron, now)
                body = job_payload({**(sch.request or {}), "gear": sch.gear_name, "runs": None}, "schedule")
            except (ValueError, KeyError):  # a row edited by hand: skip it, say so
                log.warning("schedule of %s: invalid cron %r or request %r", sch.gear_name, sch.cron, sch.request)
                continue
            reference = max(t for t in (sch.last_enqueued_at, sch.updated_at, datetime.min.replace(tzinfo=UTC))
                            if t is not None)
            busy = session.scalar(select(func.count()).select_from(Job).where(
                Job.gear_name == sch.gear_name, Job.kind == "recalibration", Job.status.in_(ACTIVE)))
            if fired <= reference or busy:
                continue
            job = Job(kind="recalibration", gear_name=sch.gear_name, status="queued", request=body, attempts=0,
                      progress={"stage": "queued", "message": f"scheduled by cron {sch.cron!r} at {fired.isoformat()}"},
                      created_at=now)
            session.add(job)
            session.flush()
            sch.last_enqueued_at = now
            created.append((int(job.id), sch.gear_name))
    for job_id, gear in created:
        log.info("schedule of %s: recalibration job %s deferred", gear, job_id)
        if dispatcher is not None:
            try:
                dispatcher.submit(job_id, gear)
            except TRANSIENT:  # the orphan sweep defers it later
                log.warning("job %s: could not be handed over; it stays queued", job_id, exc_info=True)
    return [j for j, _ in created]
