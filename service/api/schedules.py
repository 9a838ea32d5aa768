"""Recalibration schedules: ``GET /schedules``, ``GET /schedules/{gear}``, ``PUT /schedules/{gear}`` (admin).

A schedule is a cron expression (UTC; five fields, or six with seconds last) per gear. When it fires, a
``recalibration`` job of the gear is deferred with the schedule's request (default: the default calibration
of every stored run); a recalibration with no new runs since the gear's last calibration records
``skipped``. Schedules are checked every ``schedule_tick_s`` seconds (by ``shimmylab worker`` on PostgreSQL,
in the ``serve`` process on SQLite), so a cron is honoured to within that time.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Path, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field

from service.api.deps import Admin, EngineDep, Reader, SessionDep
from service.api.errors import error_responses
from service.jobs import schedules
from service.jobs.schedules import ScheduleIn, ScheduleRequest

__all__ = ["ScheduleIn", "ScheduleOut", "ScheduleRequest", "router"]

router = APIRouter(tags=["schedules"])

GearName = Annotated[str, Path(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
                               description="gear name")]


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
def list_schedules(_principal: Reader,
                   session: SessionDep) -> Any:
    """Every schedule, by gear, with its next fire time."""
    return schedules.list_schedules(session)


@router.get("/schedules/{gear}", response_model=ScheduleOut, summary="One gear's schedule",
            responses=error_responses(401, 403, 404, 422))
def get_schedule(gear: GearName, _principal: Reader,
                 session: SessionDep) -> Any:
    """The gear's schedule; 404 when it has none."""
    return schedules.get_schedule(session, gear)


@router.put("/schedules/{gear}", response_model=ScheduleOut, summary="Set a gear's recalibration schedule (admin)",
            responses={201: {"model": ScheduleOut, "description": "Schedule created"},
                       **error_responses(401, 403, 404, 422)})
async def put_schedule(body: ScheduleIn, response: Response, gear: GearName,
                       _principal: Admin,
                       engine: EngineDep) -> Any:
    """Create (201) or replace (200) the gear's schedule. 422 with the reason for an invalid cron expression
    (``field: cron``) or request; 404 for a gear the service does not know. Needs role admin.

    A new or changed schedule fires first at its next fire time after the change.
    """
    out, created = await run_in_threadpool(schedules.put_schedule, engine, gear, body)
    response.status_code = 201 if created else 200
    return out
