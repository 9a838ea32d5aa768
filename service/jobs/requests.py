"""Job rows: a :class:`~service.calibrations.CalibrationRequest` stored as a job's payload, and read back; the
use cases of jobs (start a calibration, one job, a page of them, cancel one) that the REST API and the dashboard
adapt.

The payload (``jobs.request``) is ``CalibrationRequest.model_dump()`` plus ``source`` (who asked). Payloads
written by earlier versions have the same keys and, besides, ``start``/``bounds`` (always null: nobody could set
them); they load unchanged.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Protocol

from sqlalchemy import Engine, func, select, text
from sqlalchemy.orm import Session

from service.calibrations import CalibrationRequest, select_runs
from service.db import is_sqlite, session_scope
from service.errors import ConflictError, ForbiddenError, NotFoundError, ServiceError, TooManyError
from service.tables import JOB_STATUSES, Job, utcnow

#: Job kinds, final and active states.
KINDS = ("calibration", "recalibration")
ACTIVE = JOB_STATUSES[:2]
FINAL = JOB_STATUSES[2:]
#: Who asked for a job (the calibration's ``trigger`` prefix).
SOURCES = ("api", "schedule", "bootstrap", "cli")
#: Keys of payloads written by earlier versions that the request no longer has (they were always null).
_LEGACY_KEYS = ("start", "bounds")
#: Payload key of the API key that asked for a job (absent for schedules, the bootstrap, the command line).
OWNER_KEY = "owner_key"
#: ``progress.stage`` of a cancelled job (its status is ``failed``, its error says who cancelled it).
CANCELLED = "cancelled"


#: When to ask again after :class:`QueueFullError` [s].
QUEUE_FULL_RETRY_S = 60


class QueueFullError(TooManyError):
    """An API key already has ``limit`` active (queued or running) jobs: no new one is queued (``code``
    ``queue_full``; ``active`` and ``limit`` also in ``extra``; retry after :data:`QUEUE_FULL_RETRY_S`)."""

    code: ClassVar[str] = "queue_full"

    def __init__(self, active: int, limit: int) -> None:
        super().__init__(f"this API key already has {active} queued or running calibration jobs; at most {limit} "
                         "at once (setting max_active_jobs_per_key): wait for one to finish, or cancel one "
                         "(POST /api/v1/jobs/{id}/cancel)", retry_after_s=QUEUE_FULL_RETRY_S,
                         extra={"active": active, "limit": limit})
        self.active, self.limit = active, limit


class JobFinishedError(ConflictError):
    """The job is already finished (succeeded, failed, skipped or cancelled): there is nothing to cancel
    (``code`` ``job_finished``)."""

    code: ClassVar[str] = "job_finished"


class JobNotFoundError(NotFoundError, LookupError):
    """No job has that id (``field`` ``job_id``); a :class:`LookupError` too, as it always was."""


class NotJobOwnerError(ForbiddenError):
    """The API key did not ask for the job, and is no admin key: it may not cancel it (``field`` ``job_id``)."""


def job_owner(job: Job | Mapping[str, Any]) -> int | None:
    """The id of the API key that asked for ``job`` (a row, or its :func:`job_summary`), or None (a schedule, the
    bootstrap, the command line)."""
    payload = job.get("request") if isinstance(job, Mapping) else job.request
    owner = (payload or {}).get(OWNER_KEY)
    return owner if isinstance(owner, int) and not isinstance(owner, bool) else None


def may_cancel(job: Job | Mapping[str, Any], *, key_id: int | None, role: str) -> bool:
    """An admin key may cancel any job, another key the jobs it asked for (``job``: a row or its summary)."""
    return role == "admin" or (key_id is not None and job_owner(job) == key_id)


def is_cancelled(job: Job) -> bool:
    """True for a job that was cancelled (status ``failed``, ``progress.stage`` :data:`CANCELLED`)."""
    return job.status == "failed" and (job.progress or {}).get("stage") == CANCELLED


class Dispatcher(Protocol):
    """Something that runs queued jobs: :class:`~service.jobs.runner.InProcessRunner` (SQLite) or
    :class:`~service.jobs.queue.QueueDispatcher` (PostgreSQL)."""

    #: ``in-process`` or ``procrastinate``.
    mode: str

    def submit(self, job_id: int, gear: str) -> None: ...  # arrange for job ``job_id`` (of ``gear``) to be run
    def start(self) -> Dispatcher: ...  # start threads / connections; returns itself
    def stop(self) -> None: ...  # stop; a running job is recovered later


def job_payload(req: CalibrationRequest | Mapping[str, Any], source: str = "api",
                owner: int | None = None) -> dict[str, Any]:
    """The JSON stored in ``jobs.request``: the validated request, ``source`` and the asking key's id
    (:data:`OWNER_KEY`, when there is one)."""
    if source not in SOURCES:
        raise ValueError(f"source {source!r}: expected one of {', '.join(SOURCES)}")
    if not isinstance(req, CalibrationRequest):
        req = CalibrationRequest.model_validate(req)
    return {**req.model_dump(mode="json"), "source": source, **({OWNER_KEY: int(owner)} if owner is not None else {})}


def job_trigger(job_id: int, source: str) -> str:
    """The ``calibrations.trigger`` of the calibration job ``job_id`` produces: ``<source>/job/<id>``."""
    return f"{source}/job/{int(job_id)}"


def request_of_job(job: Job) -> tuple[CalibrationRequest, str]:
    """The request a job runs and its calibration's trigger."""
    d = dict(job.request or {})
    source = d.pop("source", "api")
    d.pop(OWNER_KEY, None)
    for key in _LEGACY_KEYS:
        if not d.get(key, True):
            del d[key]
    return CalibrationRequest.model_validate(d), job_trigger(job.id, source)


def _lock_owner(session: Any, owner: int) -> None:
    """Serialise the job creations of one key (PostgreSQL: a transaction-level advisory lock; SQLite's write
    transaction already holds the database's only write lock)."""
    if not is_sqlite(session.get_bind()):
        session.execute(text("SELECT pg_advisory_xact_lock(hashtext('shimmylab-job-owner'), :owner)"),
                        {"owner": int(owner)})


def active_jobs_of(session: Any, owner: int) -> int:
    """Queued or running jobs asked for by API key ``owner`` [-]."""
    requests = session.scalars(select(Job.request).where(Job.status.in_(ACTIVE)))
    return sum(1 for r in requests if isinstance(r, Mapping) and r.get(OWNER_KEY) == owner)


def create_job(engine: Engine, request: CalibrationRequest | Mapping[str, Any], *, kind: str = "calibration",
               source: str = "api", owner: int | None = None, max_active: int = 0) -> int:
    """Insert a ``queued`` job for ``request``; return its id (nothing runs it yet: see :func:`submit_job`).

    ``owner``: the id of the API key asking. With ``max_active`` > 0 it may have at most that many active
    (queued or running) jobs: :class:`QueueFullError` beyond, checked and inserted in one transaction so that
    concurrent requests of one key cannot pass the bound together.
    """
    if kind not in KINDS:
        raise ValueError(f"job kind {kind!r}: expected one of {', '.join(KINDS)}")
    body = job_payload(request, source, owner)
    with session_scope(engine, write=True) as session:
        if owner is not None and max_active > 0:
            _lock_owner(session, owner)
            active = active_jobs_of(session, owner)
            if active >= max_active:
                raise QueueFullError(active, max_active)
        job = Job(kind=kind, gear_name=body["gear"], status="queued", request=body, attempts=0,
                  progress={"stage": "queued"}, created_at=utcnow())
        session.add(job)
        session.flush()
        return int(job.id)


def submit_job(engine: Engine, dispatcher: Dispatcher, request: CalibrationRequest | Mapping[str, Any], *,
               kind: str = "calibration", source: str = "api", owner: int | None = None,
               max_active: int = 0) -> int:
    """Create a job for ``request`` (:func:`create_job`: ``owner`` and its bound ``max_active``) and hand it to
    ``dispatcher``; return the job id.

    When the hand-over fails (the queue is unreachable) the job stays ``queued`` and the error propagates;
    the schedule tick defers such orphans again (:func:`service.jobs.queue.sweep_orphans`).
    """
    req = request if isinstance(request, CalibrationRequest) else CalibrationRequest.model_validate(request)
    job_id = create_job(engine, req, kind=kind, source=source, owner=owner, max_active=max_active)
    dispatcher.submit(job_id, req.gear)
    return job_id


def cancel_job(engine: Engine, job_id: int, *, by: str, allowed: Callable[[Job], bool] | None = None) -> Job:
    """Cancel job ``job_id``: status ``failed``, ``progress.stage`` :data:`CANCELLED`, the error saying ``by``
    whom; returns the row (detached). With ``allowed``, only a job it is true of (:class:`NotJobOwnerError` else,
    before the job's state is looked at).

    A queued job is never run (every runner claims only active jobs). A running one stops at its fit's next
    progress write (at most ``job_progress_interval_s`` later; :mod:`service.jobs.execute`) and writes no
    calibration -- unless the fit had already finished, when its calibration is kept and linked.

    Raises
    ------
    JobNotFoundError
        No such job.
    NotJobOwnerError
        ``allowed`` is false of it.
    JobFinishedError
        The job is already finished.
    """
    with session_scope(engine, write=True) as session:
        q = select(Job).where(Job.id == int(job_id))
        job = session.scalars(q if is_sqlite(engine) else q.with_for_update()).first()
        if job is None:
            raise JobNotFoundError(f"job {job_id} not found", field="job_id")
        if allowed is not None and not allowed(job):
            raise NotJobOwnerError(f"job {job_id} was not asked for by this API key; only its own key or an admin "
                                   "key may cancel it", field="job_id")
        if job.status in FINAL:
            raise JobFinishedError(f"job {job_id} is already {'cancelled' if is_cancelled(job) else job.status}: "
                                   "nothing to cancel", field="job_id")
        was = job.status
        message = f"cancelled by {by} while {was}"
        job.status, job.error, job.finished_at = "failed", message, utcnow()
        job.progress = {**(job.progress or {}), "stage": CANCELLED, "message": message}
        session.flush()
        return job


def get_job(engine: Engine, job_id: int) -> Job:
    """The job row ``job_id`` (detached); :class:`JobNotFoundError` when there is none."""
    with session_scope(engine) as session:
        job = session.get(Job, int(job_id))
        if job is None:
            raise JobNotFoundError(f"job {job_id} not found", field="job_id")
        return job


# ------------------------------------------------------------------------------------------- use cases

#: Progress keys that name a worker as ``<kind>:<host>:<pid>``: the worker running the job, and the one it was
#: recovered from.
WORKER_KEYS = ("worker", "recovered_from")


def job_summary(job: Job, *, show_worker: bool = False, show_owner: bool | None = None) -> dict[str, Any]:
    """The JSON description of a job row (the API's ``JobOut``).

    ``show_worker`` false (the default: callers below role admin) cuts every worker identity of the progress
    (:data:`WORKER_KEYS`, ``<kind>:<host>:<pid>``) to its kind and leaves the asking key's id
    (:data:`OWNER_KEY`) out of the request, so host names, PIDs and key ids are shown to admins only.
    ``show_owner`` (default: as ``show_worker``) keeps the key's id, for a caller that decides :func:`may_cancel`
    and does not show the request.
    """
    owner = show_worker if show_owner is None else show_owner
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
            "progress": progress, "message": progress.get("message"),
            "request": {k: v for k, v in (job.request or {}).items() if owner or k != OWNER_KEY},
            "queue_job_id": job.queue_job_id, "created_at": job.created_at, "started_at": job.started_at,
            "finished_at": job.finished_at, "links": links}


def job_detail(session: Session, job_id: int, *, show_worker: bool = False) -> dict[str, Any]:
    """The :func:`job_summary` of job ``job_id``; :class:`JobNotFoundError` if none."""
    job = session.get(Job, job_id)
    if job is None:
        raise JobNotFoundError(f"job {job_id} not found", field="job_id")
    return job_summary(job, show_worker=show_worker)


def job_page(session: Session, *, gear: str | None = None, status: str | None = None, kind: str | None = None,
             limit: int = 50, offset: int = 0, show_worker: bool = False, show_owner: bool | None = None
             ) -> dict[str, Any]:
    """A page of the jobs of ``gear`` with ``status`` and ``kind`` (None: any), newest first: ``{"items",
    "total", "limit", "offset"}`` with the :func:`job_summary` of each and the number matching."""
    conds = [col == value for col, value in ((Job.gear_name, gear), (Job.status, status), (Job.kind, kind))
             if value is not None]
    total = session.scalar(select(func.count()).select_from(Job).where(*conds)) or 0
    rows = session.scalars(select(Job).where(*conds).order_by(Job.id.desc()).limit(limit).offset(offset)).all()
    return {"items": [job_summary(j, show_worker=show_worker, show_owner=show_owner) for j in rows],
            "total": total, "limit": limit,
            "offset": offset}


def cancel_job_for(engine: Engine, job_id: int, *, key_id: int | None, role: str) -> dict[str, Any]:
    """Cancel job ``job_id`` for an API key (:func:`may_cancel`: an admin key any job, another its own):
    :func:`cancel_job`, by ``key <id> (<role>)``; the job's summary afterwards (the worker shown to admins)."""
    job = cancel_job(engine, job_id, by=f"key {key_id} ({role})",
                     allowed=lambda j: may_cancel(j, key_id=key_id, role=role))
    return job_summary(job, show_worker=role == "admin")


def start_calibration(engine: Engine, dispatcher: Callable[[], Dispatcher], req: CalibrationRequest, *,
                      owner: int | None, max_active: int, max_posterior_steps: int) -> dict[str, Any]:
    """Start a calibration job for ``req`` asked by API key ``owner``; the new job's :func:`job_summary`.

    The request is checked first, so a bad one is refused naming its field rather than a failed job:
    ``posterior_steps`` at most ``max_posterior_steps`` (``too_many_posterior_steps``), and runs that exist,
    belong to its gear and can determine the fit (:func:`service.calibrations.select_runs`,
    :class:`~service.calibrations.RunSelectionError`). Then the job is created and handed to ``dispatcher()``
    (:func:`submit_job`: :class:`QueueFullError` past ``max_active`` active jobs of the key;
    :class:`~service.jobs.queue.QueueUnavailableError` when the queue cannot be reached, the job left queued).
    """
    if req.posterior and req.posterior_steps > max_posterior_steps:
        raise ServiceError(f"posterior_steps = {req.posterior_steps}: at most {max_posterior_steps} (setting "
                           "max_posterior_steps)", code="too_many_posterior_steps", field="posterior_steps")
    with session_scope(engine) as session:
        select_runs(session, req, enough=True)
    job_id = submit_job(engine, dispatcher(), req, kind="calibration", source="api", owner=owner,
                        max_active=max_active)
    return job_summary(get_job(engine, job_id))
