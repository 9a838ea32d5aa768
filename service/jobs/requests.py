"""Job rows: a :class:`~service.calibrations.CalibrationRequest` stored as a job's payload, and read back.

The payload (``jobs.request``) is ``CalibrationRequest.model_dump()`` plus ``source`` (who asked). Payloads
written by earlier versions have the same keys and, besides, ``start``/``bounds`` (always null: nobody could set
them); they load unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Protocol

from sqlalchemy import Engine, select, text

from service.calibrations import CalibrationRequest
from service.db import is_sqlite, session_scope
from service.errors import ConflictError, NotFoundError, TooManyError
from service.tables import Job, utcnow

#: Job kinds, final and active states.
KINDS = ("calibration", "recalibration")
FINAL = ("succeeded", "failed", "skipped")
ACTIVE = ("queued", "running")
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


def job_owner(job: Job) -> int | None:
    """The id of the API key that asked for ``job``, or None (a schedule, the bootstrap, the command line)."""
    owner = (job.request or {}).get(OWNER_KEY)
    return owner if isinstance(owner, int) and not isinstance(owner, bool) else None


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


def cancel_job(engine: Engine, job_id: int, *, by: str) -> Job:
    """Cancel job ``job_id``: status ``failed``, ``progress.stage`` :data:`CANCELLED`, the error saying ``by``
    whom; returns the row (detached).

    A queued job is never run (every runner claims only active jobs). A running one stops at its fit's next
    progress write (at most ``job_progress_interval_s`` later; :mod:`service.jobs.execute`) and writes no
    calibration -- unless the fit had already finished, when its calibration is kept and linked.

    Raises
    ------
    JobNotFoundError
        No such job.
    JobFinishedError
        The job is already finished.
    """
    with session_scope(engine, write=True) as session:
        q = select(Job).where(Job.id == int(job_id))
        job = session.scalars(q if is_sqlite(engine) else q.with_for_update()).first()
        if job is None:
            raise JobNotFoundError(f"job {job_id} not found", field="job_id")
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
