"""Recalibration schedules: cron expressions (UTC, croniter), the tick that defers due recalibrations, and the
use cases of schedules (list, one, set; the dashboard's table) that the REST API and the dashboard adapt."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, StrictBool
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from service.calibrations import FitSettings
from service.db import is_sqlite, session_scope
from service.errors import NotFoundError, ServiceError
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


# ------------------------------------------------------------------------------------------- use cases


class ScheduleRequest(FitSettings):
    """What a scheduled recalibration fits (every stored run of the gear)."""


class ScheduleIn(BaseModel):
    """A recalibration schedule."""

    model_config = ConfigDict(extra="forbid")

    cron: str = Field(min_length=1, max_length=100, examples=["0 3 * * *"],
                      description="cron expression in UTC: minute hour day-of-month month day-of-week "
                                  "(a sixth field, seconds, is allowed), or an alias such as `@daily`")
    enabled: StrictBool = Field(True, description="false pauses the schedule (JSON true or false only: 0, 1 or "
                                "\"yes\" are refused)")
    request: ScheduleRequest | None = Field(None, description="what to fit; default the default calibration")


class ScheduleNotFoundError(NotFoundError):
    """The gear has no schedule (``field`` ``gear``)."""


def list_schedules(session: Session, now: datetime | None = None) -> list[dict[str, Any]]:
    """Every schedule by gear (:func:`schedule_summary`, with its next fire time after ``now``, UTC)."""
    now = now or utcnow()
    return [schedule_summary(s, now) for s in session.scalars(select(Schedule).order_by(Schedule.gear_name))]


def get_schedule(session: Session, gear: str) -> dict[str, Any]:
    """The :func:`schedule_summary` of ``gear``'s schedule; :class:`ScheduleNotFoundError` when it has none."""
    row = session.get(Schedule, gear)
    if row is None:
        raise ScheduleNotFoundError(f"gear {gear!r} has no schedule; PUT /api/v1/schedules/{gear} makes one",
                                    field="gear")
    return schedule_summary(row)


def put_schedule(engine: Engine, gear: str, body: ScheduleIn) -> tuple[dict[str, Any], bool]:
    """Create or replace ``gear``'s schedule; (its :func:`schedule_summary`, whether it was created).

    Raises
    ------
    ServiceError
        ``invalid_cron`` (field ``cron``) for an invalid cron expression (:func:`validate_cron`).
    NotFoundError
        ``unknown_gear`` (field ``gear``) for a gear the service does not know (a bundled gear not yet registered
        is registered on first use: :func:`service.gears.resolve_gear`); the message lists the registered gears.
    """
    from service import gears

    try:
        cron = validate_cron(body.cron)
    except CronError as exc:
        raise ServiceError(f"cron: {exc}", code="invalid_cron", field="cron") from None
    req = (body.request or ScheduleRequest()).model_dump()
    try:
        gears.resolve_gear(engine, gear)
    except gears.GearNotFoundError as exc:
        raise NotFoundError(str(exc), code="unknown_gear", field="gear") from None
    with session_scope(engine, write=True) as session:
        row = session.get(Schedule, gear)
        created = row is None
        if created:
            row = Schedule(gear_name=gear, cron=cron, enabled=body.enabled, request=req, updated_at=utcnow())
            session.add(row)
        else:
            row.cron, row.enabled, row.request, row.updated_at = cron, body.enabled, req, utcnow()
        session.flush()
        return schedule_summary(row), created


def next_runs(cron: str, now: datetime, n: int = 3) -> list[datetime]:
    """The next ``n`` fire times of a cron expression after ``now`` (UTC)."""
    times, t = [], now
    for _ in range(n):
        t = cron_next(cron, t)
        times.append(t)
    return times


def schedule_table(session: Session, gears: Sequence[str], now: datetime | None = None) -> list[dict[str, Any]]:
    """One row per gear name of ``gears``: its :func:`schedule_summary` (or an empty, disabled one) and, when it
    is enabled, its next 3 fire times after ``now`` (``next_runs``, UTC)."""
    now = now or utcnow()
    rows = {s.gear_name: s for s in session.scalars(select(Schedule))}
    out = []
    for name in gears:
        row = rows.get(name)
        item = schedule_summary(row, now) if row is not None else {"gear": name, "cron": "", "enabled": False,
                                                                   "next_run_at": None}
        item["next_runs"] = next_runs(item["cron"], now) if item.get("cron") and item.get("enabled") else []
        out.append(item)
    return out
