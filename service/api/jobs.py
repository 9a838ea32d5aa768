"""Jobs: ``GET /jobs/{id}`` (status, progress, calibration, error, timestamps) and ``GET /jobs``.

This router also owns the job machinery of the API process (its lifespan, merged into the app's): on SQLite
it starts the :class:`service.jobs.InProcessRunner` (calibrations in a background thread, the schedule check
on a timer, recovery of interrupted jobs); on PostgreSQL it provides a :class:`service.jobs.QueueDispatcher`
that defers to procrastinate (``shimmylab worker`` runs the jobs), opening its connection on first use.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import datetime
from typing import Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from service.api.deps import Principal, get_engine, get_session, require_role
from service.api.errors import ApiError, error_responses
from service.db import is_sqlite
from service.jobs import Dispatcher, InProcessRunner, QueueDispatcher, build_queue_app, close_dispatcher, job_summary
from service.settings import Settings
from service.tables import Job

log = logging.getLogger("shimmylab.api.jobs")
MAX_ID = 2**31 - 1


class LazyQueueDispatcher:
    """A :class:`~service.jobs.QueueDispatcher` whose procrastinate app is opened at the first defer."""

    mode = "procrastinate"

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.settings = settings
        self._inner: QueueDispatcher | None = None
        self._lock = threading.Lock()

    def submit(self, job_id: int, gear: str) -> None:
        """Defer job ``job_id`` to procrastinate."""
        with self._lock:
            if self._inner is None:
                app = build_queue_app(self.engine, self.settings)
                app.open()
                self._inner = QueueDispatcher(self.engine, app)
        self._inner.submit(job_id, gear)

    def close(self) -> None:
        """Close the queue connections (if opened)."""
        with self._lock:
            if self._inner is not None:
                self._inner.close()
                self._inner = None


def _make_dispatcher(engine: Engine, settings: Settings) -> Dispatcher:
    if is_sqlite(engine):
        return InProcessRunner(engine, settings).start()
    return LazyQueueDispatcher(engine, settings)


def _close(dispatcher: Any) -> None:
    if isinstance(dispatcher, LazyQueueDispatcher):
        dispatcher.close()
    else:
        close_dispatcher(dispatcher)


@asynccontextmanager
async def job_lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Start the job dispatcher of the API process (module docstring); stop it at shutdown."""
    state = app.state
    engine = getattr(state, "engine", None)
    dispatcher = None
    if engine is not None and getattr(state, "job_dispatcher", None) is None:
        dispatcher = await run_in_threadpool(_make_dispatcher, engine, state.settings)
        state.job_dispatcher = dispatcher
    try:
        yield
    finally:
        if dispatcher is not None:
            state.job_dispatcher = None
            await run_in_threadpool(_close, dispatcher)


router = APIRouter(tags=["jobs"], lifespan=job_lifespan)
_dispatcher_lock = threading.Lock()


def get_dispatcher(request: Request) -> Dispatcher:
    """The app's job dispatcher (started by the lifespan; made here when the lifespan did not run)."""
    state = request.app.state
    dispatcher = getattr(state, "job_dispatcher", None)
    if dispatcher is None:
        with _dispatcher_lock:
            dispatcher = getattr(state, "job_dispatcher", None)
            if dispatcher is None:
                dispatcher = state.job_dispatcher = _make_dispatcher(get_engine(request), state.settings)
    return dispatcher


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
    progress: dict[str, Any] = Field(description="`stage`, `evaluations` (forward-model evaluations so far), "
                                     "`chisqr`, `worker`, `attempt`, `updated_at`, `message`")
    message: str | None = Field(description="one line on the outcome, e.g. why a recalibration was skipped")
    request: dict[str, Any] = Field(description="the calibration request (gear, runs, vary, variant, method, ...)")
    queue_job_id: int | None = Field(description="procrastinate job id (PostgreSQL), null in-process")
    created_at: datetime | None = Field(description="when the job was created (UTC)")
    started_at: datetime | None = Field(description="when its first attempt started (UTC)")
    finished_at: datetime | None = Field(description="when it finished (UTC)")
    links: dict[str, str] = Field(description="`self`, and `calibration` once there is one")


class JobPage(BaseModel):
    """A page of jobs, newest first."""

    items: list[JobOut]
    total: int = Field(description="jobs matching the filters [-]")
    limit: int = Field(description="page size [-]")
    offset: int = Field(description="jobs skipped [-]")


def job_out(job: Job) -> dict[str, Any]:
    """The :class:`JobOut` body of a job row."""
    out = job_summary(job)
    links = {"self": f"/api/v1/jobs/{job.id}"}
    if job.calibration_id is not None:
        links["calibration"] = f"/api/v1/calibrations/{job.calibration_id}"
    out["links"] = links
    return out


@router.get("/jobs/{job_id}", response_model=JobOut, summary="One job",
            responses=error_responses(401, 403, 404, 422))
def get_job(job_id: int = Path(..., ge=1, le=MAX_ID, description="job id"),
            _principal: Principal = Depends(require_role("reader")), session: Session = Depends(get_session)) -> Any:
    """Status, progress, the calibration it produced, error, attempts and timestamps of a job."""
    job = session.get(Job, job_id)
    if job is None:
        raise ApiError(404, "not_found", f"job {job_id} not found", field="job_id")
    return job_out(job)


@router.get("/jobs", response_model=JobPage, summary="List jobs", responses=error_responses(401, 403, 422))
def list_jobs(gear: str | None = Query(None, max_length=200, description="gear name"),
              status: Literal["queued", "running", "succeeded", "failed", "skipped"] | None = Query(
                  None, description="job state"),
              kind: Literal["calibration", "recalibration"] | None = Query(None, description="job kind"),
              limit: int = Query(50, ge=1, le=500, description="page size [-]"),
              offset: int = Query(0, ge=0, le=MAX_ID, description="jobs to skip [-]"),
              _principal: Principal = Depends(require_role("reader")),
              session: Session = Depends(get_session)) -> Any:
    """Jobs matching the filters, newest first, with the total count."""
    conds = []
    if gear is not None:
        conds.append(Job.gear_name == gear)
    if status is not None:
        conds.append(Job.status == status)
    if kind is not None:
        conds.append(Job.kind == kind)
    total = session.scalar(select(func.count()).select_from(Job).where(*conds)) or 0
    rows = session.scalars(select(Job).where(*conds).order_by(Job.id.desc()).limit(limit).offset(offset)).all()
    return {"items": [job_out(j) for j in rows], "total": total, "limit": limit, "offset": offset}
