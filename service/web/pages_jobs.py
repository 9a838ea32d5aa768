"""The dashboard's jobs page: the job history (a Cancel button where the user may cancel), the recalibration
schedules, and the two forms that cancel a job and set a schedule (the same use cases as the REST API:
:func:`service.jobs.requests.cancel_job_for`, :func:`service.jobs.schedules.put_schedule`)."""

from __future__ import annotations

from urllib.parse import urlencode

from fastapi import APIRouter, Form, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import RedirectResponse, Response

from service import gears as gear_registry
from service.api.deps import EngineDep, Id32, SessionDep, id_query
from service.auth import has_role
from service.errors import ServiceError
from service.jobs import schedules
from service.jobs.requests import ACTIVE, cancel_job_for, job_page, may_cancel
from service.web.render import PageAdmin, PageUploader, PageUser, check_form_csrf, render

router = APIRouter()

#: Jobs shown, newest first.
JOBS_SHOWN = 100


@router.get("/jobs")
def jobs_page(request: Request, user: PageUser, session: SessionDep,
              saved: str | None = None, error: str | None = None, error_gear: str | None = None,
              cancelled: int | None = id_query("the job just cancelled"), cancel_error: str | None = None,
              error_job: int | None = id_query("the job a cancel failed for")) -> Response:
    """Job history (live status of the unfinished ones), a Cancel button on the active jobs the user may cancel
    (admin: any; uploader: its key's own), and the recalibration schedules."""
    key = user.key
    uploader = has_role(key.role, "uploader")
    jobs = [{**j, "can_cancel": j["status"] in ACTIVE and uploader and may_cancel(j, key_id=key.id, role=key.role)}
            for j in job_page(session, limit=JOBS_SHOWN, show_worker=key.role == "admin", show_owner=True)["items"]]
    table = schedules.schedule_table(session, gear_registry.gear_names(session))
    return render(request, "jobs.html", user, active="jobs", jobs=jobs, schedules=table, saved=saved,
                  error=error, error_gear=error_gear, cancelled=cancelled, cancel_error=cancel_error,
                  error_job=error_job)


@router.post("/jobs/{job_id}/cancel")
async def cancel_job_form(job_id: Id32, user: PageUploader, engine: EngineDep,
                          csrf_token: str = Form("")) -> Response:
    """Cancel a job from its row's button (CSRF token): the same function as ``POST /api/v1/jobs/{id}/cancel``."""
    check_form_csrf(user, csrf_token)
    try:
        await run_in_threadpool(cancel_job_for, engine, job_id, key_id=user.key.id, role=user.key.role)
    except ServiceError as exc:
        return RedirectResponse("/jobs?" + urlencode({"cancel_error": str(exc), "error_job": job_id}),
                                status_code=303)
    return RedirectResponse("/jobs?" + urlencode({"cancelled": job_id}), status_code=303)


@router.post("/jobs/schedules/{gear}")
async def save_schedule(gear: str, user: PageAdmin, engine: EngineDep, cron: str = Form(""),
                        enabled: str | None = Form(None), csrf_token: str = Form("")) -> Response:
    """Set a gear's schedule from the form (admin, CSRF token): the same function as ``PUT /schedules/{gear}``."""
    check_form_csrf(user, csrf_token)
    try:
        body = schedules.ScheduleIn(cron=cron.strip() or "-", enabled=enabled is not None)
        await run_in_threadpool(schedules.put_schedule, engine, gear, body)
    except ServiceError as exc:
        return RedirectResponse("/jobs?" + urlencode({"error": str(exc), "error_gear": gear}), status_code=303)
    except ValueError as exc:  # pydantic's ValidationError
        return RedirectResponse("/jobs?" + urlencode({"error": str(exc).splitlines()[-1], "error_gear": gear}),
                                status_code=303)
    return RedirectResponse("/jobs?" + urlencode({"saved": gear}), status_code=303)
