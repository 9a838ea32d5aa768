"""Jobs: ``GET /jobs/{id}`` (status, progress, calibration, error, timestamps), ``GET /jobs`` and
``POST /jobs/{id}/cancel``.

This router also owns the job dispatcher of the API process (its lifespan, merged into the app's):
:func:`service.jobs.make_dispatcher` -- on SQLite the :class:`~service.jobs.InProcessRunner` (jobs in a
background thread), on PostgreSQL a :class:`~service.jobs.QueueDispatcher` that defers to procrastinate
(``shimmylab worker`` runs the jobs), opening its connection on first use.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import datetime
from typing import Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from service.api.deps import Principal, get_engine, get_session, id_path, offset_query, require_role
from service.api.errors import ApiError, error_responses
from service.api.types import Page
from service.db import session_scope
from service.gears import NAME_PATTERN
from service.jobs import Dispatcher, make_dispatcher
from service.jobs.requests import cancel_job, is_cancelled, job_owner
from service.tables import Job


@asynccontextmanager
async def job_lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Start the job dispatcher of the API process (module docstring); stop it at shutdown."""
    state = app.state
    dispatcher = None
    if getattr(state, "engine", None) is not None and getattr(state, "job_dispatcher", None) is None:
        dispatcher = make_dispatcher(state.engine, state.settings)
        state.job_dispatcher = await run_in_threadpool(dispatcher.start)
    try:
        yield
    finally:
        if dispatcher is not None:
            state.job_dispatcher = None
            await run_in_threadpool(dispatcher.stop)


router = APIRouter(tags=["jobs"], lifespan=job_lifespan)
_dispatcher_lock = threading.Lock()


def get_dispatcher(request: Request) -> Dispatcher:
    """The app's job dispatcher (started by the lifespan; made here when the lifespan did not run)."""
    state = request.app.state
    with _dispatcher_lock:
        if getattr(state, "job_dispatcher", None) is None:
            state.job_dispatcher = make_dispatcher(get_engine(request), state.settings).start()
    return state.job_dispatcher


class JobOut(BaseModel):
    """A calibration job."""

    id: int = Field(description="job id")
    kind: Literal["calibration", "recalibration"] = Field(
        description="`calibration` (on demand) or `recalibration` (scheduled; `skipped` without new runs)")
    gear: str = Field(description="gear name")
    status: Literal["queued", "running", "succeeded", "failed", "skipped"] = Field(description="job state")
    calibration_id: int | None = Field(description="the calibration the job produced (when finished)")
    error: str | None = Field(description="why it failed (or the last transient error while retrying)")
    attempts: int = Field(description="attempts started so far [-]")
    cancelled: bool = Field(description="true: the job was cancelled (its status is `failed`, `error` says by "
                                        "whom)")
    progress: dict[str, Any] = Field(description="`stage` (`queued`, `starting`, `fitting`, `done`, `retrying`, "
                                     "`cancelled`, `timed_out`), `evaluations` (forward-model evaluations so far), "
                                     "`chisqr`, `worker`, `attempt`, `updated_at`, `message`")
    message: str | None = Field(description="one line on the outcome, e.g. why a recalibration was skipped")
    request: dict[str, Any] = Field(description="the calibration request (gear, runs, vary, variant, method, ...)")
    queue_job_id: int | None = Field(description="procrastinate job id (PostgreSQL), null in-process")
    created_at: datetime | None = Field(description="when the job was created (UTC)")
    started_at: datetime | None = Field(description="when its first attempt started (UTC)")
    finished_at: datetime | None = Field(description="when it finished (UTC)")
    links: dict[str, str] = Field(description="`self`, and `calibration` once there is one")


class JobPage(Page[JobOut]):
    """A page of jobs, newest first."""

    total: int = Field(description="jobs matching the filters [-]")
    offset: int = Field(description="jobs skipped [-]")


#: Progress keys that name a worker as ``<kind>:<host>:<pid>``: the worker running the job, and the one it was
#: recovered from.
WORKER_KEYS = ("worker", "recovered_from")


def job_summary(job: Job, *, show_worker: bool = False) -> dict[str, Any]:
    """The :class:`JobOut` body of a job row.

    ``show_worker`` false (the default: callers below role admin) cuts every worker identity of the progress
    (:data:`WORKER_KEYS`, ``<kind>:<host>:<pid>``) to its kind, so host names and PIDs are shown to admins only.
    """
    progress = dict(job.progress or {})
    for key in () if show_worker else WORKER_KEYS:
        if isinstance(progress.get(key), str):
            progress[key] = progress[key].split(":", 1)[0]
    links = {"self": f"/api/v1/jobs/{job.id}"}
    if job.calibration_id is not None:
        links["calibration"] = f"/api/v1/calibrations/{job.calibration_id}"
    return {"id": job.id, "kind": job.kind, "gear": job.gear_name, "status": job.status,
            "calibration_id": job.calibration_id, "error": job.error, "attempts": job.attempts,
            "cancelled": is_cancelled(job),
            "progress": progress, "message": progress.get("message"), "request": job.request,
            "queue_job_id": job.queue_job_id, "created_at": job.created_at, "started_at": job.started_at,
            "finished_at": job.finished_at, "links": links}


@router.get("/jobs/{job_id}", response_model=JobOut, summary="One job",
            responses=error_responses(401, 403, 404, 422))
def get_job(job_id: int = id_path("job id"),
            principal: Principal = Depends(require_role("reader")), session: Session = Depends(get_session)) -> Any:
    """Status, progress, the calibration it produced, error, attempts and timestamps of a job. The worker's host
    name and PID (`progress.worker`) are shown to admin keys only."""
    job = session.get(Job, job_id)
    if job is None:
        raise ApiError(404, "not_found", f"job {job_id} not found", field="job_id")
    return job_summary(job, show_worker=principal.role == "admin")


@router.get("/jobs", response_model=JobPage, summary="List jobs", responses=error_responses(401, 403, 422))
def list_jobs(gear: str | None = Query(None, max_length=200, pattern=f"^{NAME_PATTERN}$", description="gear name"),
              status: Literal["queued", "running", "succeeded", "failed", "skipped"] | None = Query(
                  None, description="job state"),
              kind: Literal["calibration", "recalibration"] | None = Query(None, description="job kind"),
              limit: int = Query(50, ge=1, le=500, description="page size [-]"),
              offset: int = offset_query("jobs to skip [-]"),
              principal: Principal = Depends(require_role("reader")),
              session: Session = Depends(get_session)) -> Any:
    """Jobs matching the filters, newest first, with the total count (worker host and PID for admins only)."""
    conds = [col == value for col, value in ((Job.gear_name, gear), (Job.status, status), (Job.kind, kind))
             if value is not None]
    total = session.scalar(select(func.count()).select_from(Job).where(*conds)) or 0
    rows = session.scalars(select(Job).where(*conds).order_by(Job.id.desc()).limit(limit).offset(offset)).all()
    admin = principal.role == "admin"
    return {"items": [job_summary(j, show_worker=admin) for j in rows], "total": total, "limit": limit,
            "offset": offset}


def may_cancel(job: Job, principal: Principal) -> bool:
    """An admin may cancel any job, an uploader the jobs its own key asked for."""
    return principal.role == "admin" or (principal.key_id is not None and job_owner(job) == principal.key_id)


def cancel(engine: Engine, job_id: int, principal: Principal) -> dict[str, Any]:
    """Cancel job ``job_id`` for ``principal`` (the route's rules); the job's body afterwards."""
    with session_scope(engine) as session:
        job = session.get(Job, job_id)
        if job is None:
            raise ApiError(404, "not_found", f"job {job_id} not found", field="job_id")
        if not may_cancel(job, principal):
            raise ApiError(403, "forbidden", f"job {job_id} was not asked for by this API key; only its own key or an "
                           "admin key may cancel it", field="job_id")
    job = cancel_job(engine, job_id, by=f"key {principal.key_id} ({principal.role})")
    return job_summary(job, show_worker=principal.role == "admin")


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, summary="Cancel a queued or running job",
             responses={409: {"model": error_responses(409)[409]["model"],
                              "description": "The job is already finished (`job_finished`)"},
                        **error_responses(401, 403, 404, 422, 429)})
async def cancel_job_route(job_id: int = id_path("job id"), principal: Principal = Depends(require_role("uploader")),
                           engine: Engine = Depends(get_engine)) -> Any:
    """Cancel a job: a queued one never runs; a running one stops at its fit's next progress write (within
    `job_progress_interval_s`) and writes no calibration. The job becomes `failed` with `cancelled` true and
    `error` saying by whom. 409 `job_finished` for a finished job. An uploader key may cancel the jobs it asked
    for, an admin key any job."""
    return await run_in_threadpool(cancel, engine, job_id, principal)
