"""Job rows: a :class:`~service.calibrations.CalibrationRequest` stored as a job's payload, and read back.

The payload (``jobs.request``) is ``CalibrationRequest.model_dump()`` plus ``source`` (who asked). Payloads
written before issue 9 have the same keys and, besides, ``start``/``bounds`` (always null: nobody could set
them); they load unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

from sqlalchemy import Engine

from service.calibrations import CalibrationRequest
from service.db import session_scope
from service.tables import Job, utcnow

#: Job kinds, final and active states.
KINDS = ("calibration", "recalibration")
FINAL = ("succeeded", "failed", "skipped")
ACTIVE = ("queued", "running")
#: Who asked for a job (the calibration's ``trigger`` prefix).
SOURCES = ("api", "schedule", "bootstrap", "cli")
#: Keys of payloads written before issue 9 that the request no longer has (they were always null).
_LEGACY_KEYS = ("start", "bounds")


class Dispatcher(Protocol):
    """Something that runs queued jobs: :class:`~service.jobs.runner.InProcessRunner` (SQLite) or
    :class:`~service.jobs.queue.QueueDispatcher` (PostgreSQL)."""

    #: ``in-process`` or ``procrastinate``.
    mode: str

    def submit(self, job_id: int, gear: str) -> None: ...  # arrange for job ``job_id`` (of ``gear``) to be run
    def start(self) -> Dispatcher: ...  # start threads / connections; returns itself
    def stop(self) -> None: ...  # stop; a running job is recovered later


def job_payload(req: CalibrationRequest | Mapping[str, Any], source: str = "api") -> dict[str, Any]:
    """The JSON stored in ``jobs.request``: the validated request and ``source``."""
    if source not in SOURCES:
        raise ValueError(f"source {source!r}: expected one of {', '.join(SOURCES)}")
    if not isinstance(req, CalibrationRequest):
        req = CalibrationRequest.model_validate(req)
    return {**req.model_dump(mode="json"), "source": source}


def job_trigger(job_id: int, source: str) -> str:
    """The ``calibrations.trigger`` of the calibration job ``job_id`` produces: ``<source>/job/<id>``."""
    return f"{source}/job/{int(job_id)}"


def request_of_job(job: Job) -> tuple[CalibrationRequest, str]:
    """The request a job runs and its calibration's trigger."""
    d = dict(job.request or {})
    source = d.pop("source", "api")
    for key in _LEGACY_KEYS:
        if not d.get(key, True):
            del d[key]
    return CalibrationRequest.model_validate(d), job_trigger(job.id, source)


def create_job(engine: Engine, request: CalibrationRequest | Mapping[str, Any], *, kind: str = "calibration",
               source: str = "api") -> int:
    """Insert a ``queued`` job for ``request``; return its id (nothing runs it yet: see :func:`submit_job`)."""
    if kind not in KINDS:
        raise ValueError(f"job kind {kind!r}: expected one of {', '.join(KINDS)}")
    body = job_payload(request, source)
    with session_scope(engine, write=True) as session:
        job = Job(kind=kind, gear_name=body["gear"], status="queued", request=body, attempts=0,
                  progress={"stage": "queued"}, created_at=utcnow())
        session.add(job)
        session.flush()
        return int(job.id)


def submit_job(engine: Engine, dispatcher: Dispatcher, request: CalibrationRequest | Mapping[str, Any], *,
               kind: str = "calibration", source: str = "api") -> int:
    """Create a job for ``request`` and hand it to ``dispatcher``; return the job id.

    When the hand-over fails (the queue is unreachable) the job stays ``queued`` and the error propagates;
    the schedule tick defers such orphans again (:func:`service.jobs.queue.sweep_orphans`).
    """
    req = request if isinstance(request, CalibrationRequest) else CalibrationRequest.model_validate(request)
    job_id = create_job(engine, req, kind=kind, source=source)
    dispatcher.submit(job_id, req.gear)
    return job_id


def get_job(engine: Engine, job_id: int) -> Job:
    """The job row ``job_id`` (detached); LookupError when there is none."""
    with session_scope(engine) as session:
        job = session.get(Job, int(job_id))
        if job is None:
            raise LookupError(f"job {job_id} not found")
        return job
