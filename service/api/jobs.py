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
from typing import Annotated, Any, Literal

from fastapi import APIRouter, FastAPI, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field

from service.api.deps import (
    EngineDep,
    Id32,
    Reader,
    SessionDep,
    Uploader,
    get_engine,
    offset_query,
)
from service.api.errors import error_responses
from service.api.types import Page
from service.gears import NAME_PATTERN
from service.jobs import Dispatcher, make_dispatcher
from service.jobs.requests import cancel_job_for, job_detail, job_page
from service.tables import JobStatus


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


JobId = Annotated[Id32, Path(description="job id")]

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
    status: JobStatus = Field(description="job state")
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


@router.get("/jobs/{job_id}", response_model=JobOut, summary="One job",
            responses=error_responses(401, 403, 404, 422))
def get_job(job_id: JobId,
            principal: Reader, session: SessionDep) -> Any:
    """Status, progress, the calibration it produced, error, attempts and timestamps of a job. The worker's host
    name and PID (`progress.worker`) are shown to admin keys only."""
    return job_detail(session, job_id, show_worker=principal.role == "admin")


@router.get("/jobs", response_model=JobPage, summary="List jobs", responses=error_responses(401, 403, 422))
def list_jobs(*, gear: str | None = Query(None, max_length=200, pattern=f"^{NAME_PATTERN}$", description="gear name"),
              status: JobStatus | None = Query(
                  None, description="job state"),
              kind: Literal["calibration", "recalibration"] | None = Query(None, description="job kind"),
              limit: int = Query(50, ge=1, le=500, description="page size [-]"),
              offset: int = offset_query("jobs to skip [-]"),
              principal: Reader,
              session: SessionDep) -> Any:
    """Jobs matching the filters, newest first, with the total count (worker host and PID for admins only)."""
    return job_page(session, gear=gear, status=status, kind=kind, limit=limit, offset=offset,
                    show_worker=principal.role == "admin")


@router.post("/jobs/{job_id}/cancel", response_model=JobOut, summary="Cancel a queued or running job",
             responses={409: {"model": error_responses(409)[409]["model"],
                              "description": "The job is already finished (`job_finished`)"},
                        **error_responses(401, 403, 404, 422, 429)})
async def cancel_job_route(job_id: JobId, principal: Uploader,
                           engine: EngineDep) -> Any:
    """Cancel a job: a queued one never runs; a running one stops at its fit's next progress write (within
    `job_progress_interval_s`) and writes no calibration. The job becomes `failed` with `cancelled` true and
    `error` saying by whom. 409 `job_finished` for a finished job. An uploader key may cancel the jobs it asked
    for, an admin key any job."""
    return await run_in_threadpool(cancel_job_for, engine, job_id, key_id=principal.key_id, role=principal.role)
