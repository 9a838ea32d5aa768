"""Recalibration schedules: ``GET /schedules``, ``GET /schedules/{gear}``, ``PUT /schedules/{gear}`` (admin).

A schedule is a cron expression (UTC; five fields, or six with seconds last) per gear. When it fires, a
``recalibration`` job of the gear is deferred with the schedule's request (default: the default calibration
of every stored run); a recalibration with no new runs since the gear's last calibration records
``skipped``. Schedules are checked every ``schedule_tick_s`` seconds (by ``shimmylab worker`` on PostgreSQL,
in the ``serve`` process on SQLite), so a cron is honoured to within that time.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import APIRouter, Depends, Path, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field, StrictBool
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from service.api.calibrations import check_gear_known
from service.api.deps import Principal, get_engine, get_session, require_role
from service.api.errors import ApiError, error_responses
from service.calibrations import FitSettings
from service.db import session_scope
from service.jobs.schedules import CronError, schedule_summary, validate_cron
from service.tables import Schedule, utcnow

router = APIRouter(tags=["schedules"])

GearName = Path(..., min_length=1, max_length=200, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="gear name")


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


class ScheduleOut(BaseModel):
    """A stored schedule."""

    gear: str = Field(description="gear name")
    cron: str = Field(description="cron expression (UTC)")
    enabled: bool
    request: dict[str, Any] = Field(description="what a recalibration fits")
    updated_at: datetime | None = Field(description="last change (UTC)")
    last_enqueued_at: datetime | None = Field(description="when it last deferred a recalibration (UTC)")
    next_run_at: datetime | None = Field(description="its next fire time (UTC); null when disabled")


@router.get("/schedules", response_model=list[ScheduleOut], summary="List recalibration schedules",
            responses=error_responses(401, 403))
def list_schedules(_principal: Principal = Depends(require_role("reader")),
                   session: Session = Depends(get_session)) -> Any:
    """Every schedule, by gear, with its next fire time."""
    now = utcnow()
    return [schedule_summary(s, now) for s in session.scalars(select(Schedule).order_by(Schedule.gear_name))]


@router.get("/schedules/{gear}", response_model=ScheduleOut, summary="One gear's schedule",
            responses=error_responses(401, 403, 404, 422))
def get_schedule(gear: str = GearName, _principal: Principal = Depends(require_role("reader")),
                 session: Session = Depends(get_session)) -> Any:
    """The gear's schedule; 404 when it has none."""
    row = session.get(Schedule, gear)
    if row is None:
        raise ApiError(404, "not_found", f"gear {gear!r} has no schedule; PUT /api/v1/schedules/{gear} makes one",
                       field="gear")
    return schedule_summary(row)


def _put(engine: Engine, gear: str, body: ScheduleIn) -> tuple[dict[str, Any], bool]:
    try:
        cron = validate_cron(body.cron)
    except CronError as exc:
        raise ApiError(422, "invalid_cron", f"cron: {exc}", field="cron") from None
    req = (body.request or ScheduleRequest()).model_dump()
    check_gear_known(engine, gear, field="gear")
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


@router.put("/schedules/{gear}", response_model=ScheduleOut, summary="Set a gear's recalibration schedule (admin)",
            responses={201: {"model": ScheduleOut, "description": "Schedule created"},
                       **error_responses(401, 403, 404, 422)})
async def put_schedule(body: ScheduleIn, response: Response, gear: str = GearName,
                       _principal: Principal = Depends(require_role("admin")),
                       engine: Engine = Depends(get_engine)) -> Any:
    """Create (201) or replace (200) the gear's schedule. 422 with the reason for an invalid cron expression
    (``field: cron``) or request; 404 for a gear the service does not know. Needs role admin.

    A new or changed schedule fires first at its next fire time after the change.
    """
    out, created = await run_in_threadpool(_put, engine, gear, body)
    response.status_code = 201 if created else 200
    return out
