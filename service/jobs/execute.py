"""The job function both backends run (:func:`run_calibration_job`), what counts as transient, worker heartbeats.

A job runs in three steps. **Claim** (one write transaction): a finished job is left alone (idempotent); a job
whose calibration already exists (found by its trigger ``<source>/job/<id>``: a process died between writing
it and finishing the job) is finished from it, not fitted again; otherwise the job becomes ``running`` under
the worker's name (its lease: the worker's heartbeat), ``attempts`` + 1. **Fit**:
:func:`service.calibrations.run_calibration`, which writes the calibration row once, whole, at the end (a job
that dies mid-fit leaves none); progress goes to ``jobs.progress`` every ``job_progress_interval_s``.
**Finish**: the job's status from the calibration row.

Stopping: each progress write updates the job only while it is ``running``; a job cancelled meanwhile
(:func:`service.jobs.requests.cancel_job`) stops the fit there, at most ``job_progress_interval_s`` after the
cancel, and writes no calibration. A fit running longer than ``calibration_time_limit_s`` is stopped at its next
forward-model evaluation and the job fails saying so (no calibration row either). Both are checked between
forward-model evaluations: a single evaluation is not interrupted.

Errors: a fit that fails on its data is a ``failed`` calibration row, and runs that cannot be selected fail
the job; neither is retried. Only :data:`TRANSIENT` errors put the job back to ``queued`` and propagate for a
retry, until the last attempt fails it. Any other exception is a bug: the job fails and the exception
propagates (logged, not retried).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
import time
from collections.abc import Callable
from datetime import timedelta
from typing import Any

from pydantic import ValidationError
from sqlalchemy import Engine, select, update
from sqlalchemy import exc as sa_exc
from sqlalchemy.orm import Session

from calibration.errors import ShimmyError
from service import tables
from service.calibrations import run_calibration
from service.db import is_sqlite, session_scope
from service.jobs.requests import CANCELLED, FINAL, request_of_job
from service.settings import Settings, get_settings
from service.tables import Job, Worker, utcnow

log = logging.getLogger("shimmylab.jobs")

#: Infrastructure errors, the only ones retried: the database (locked, gone, pool exhausted), the network.
TRANSIENT: tuple[type[Exception], ...] = (sa_exc.OperationalError, sa_exc.InterfaceError, sa_exc.DisconnectionError,
                                          sa_exc.TimeoutError, OSError)


def default_worker_name(kind: str = "worker") -> str:
    """``<kind>:<host>:<pid>``, e.g. ``worker:lab-1:4242`` (``serve`` for the in-process runner)."""
    return f"{kind}:{socket.gethostname()}:{os.getpid()}"


def heartbeat(engine: Engine, name: str) -> None:
    """Record that worker ``name`` is alive (``workers.seen_at``: the lease of its jobs; ``/health`` reads it)."""
    with session_scope(engine, write=True) as session:
        row = session.get(Worker, name)
        if row is None:
            session.add(Worker(name=name, seen_at=utcnow()))
        else:
            row.seen_at = utcnow()


def forget_worker(engine: Engine, name: str) -> None:
    """Remove worker ``name``'s heartbeat row (clean shutdown)."""
    with contextlib.suppress(*TRANSIENT), session_scope(engine, write=True) as session:
        row = session.get(Worker, name)
        if row is not None:
            session.delete(row)


def worker_alive(session: Session, name: str | None, stalled_s: float) -> bool:
    """True when worker ``name`` sent a heartbeat in the last ``stalled_s`` seconds."""
    row = session.get(Worker, name) if name else None
    return row is not None and row.seen_at >= utcnow() - timedelta(seconds=stalled_s)


class JobStopped(Exception):  # noqa: N818 - not an error of the fit: the job was stopped from outside
    """The fit of a job was stopped: the job was cancelled, or it ran past ``calibration_time_limit_s``."""

    def __init__(self, message: str, *, cancelled: bool) -> None:
        super().__init__(message)
        self.cancelled = cancelled


class _ProgressWriter:
    """The fit's progress callback: ``jobs.progress`` updated at most every ``interval`` seconds, while the job
    is still ``running``; raises :class:`JobStopped` when it is not (cancelled) or when the fit has run for
    ``limit_s`` seconds (0: no limit)."""

    def __init__(self, engine: Engine, job_id: int, base: dict[str, Any], interval: float,
                 echo: Callable[[int, float], None] | None, limit_s: float = 0.0) -> None:
        self.engine, self.job_id, self.base, self.interval, self.echo = engine, job_id, base, interval, echo
        self.last = -math.inf
        self.limit_s = limit_s
        self.started = time.monotonic()

    def __call__(self, n: int, chi2: float) -> None:
        if self.echo is not None:
            self.echo(n, chi2)
        now = time.monotonic()
        if self.limit_s > 0 and now - self.started > self.limit_s:
            raise JobStopped(f"stopped after {now - self.started:.0f} s: a calibration may run at most "
                             f"{self.limit_s:g} s (setting calibration_time_limit_s); ask for less (fewer "
                             "parameters, no posterior or fewer posterior_steps)", cancelled=False)
        if now - self.last < self.interval:
            return
        self.last = now
        self.base.update(stage="fitting", evaluations=int(n), chisqr=float(chi2) if math.isfinite(chi2) else None,
                         updated_at=utcnow().isoformat())
        try:
            with session_scope(self.engine, write=True) as session:
                written = session.execute(update(Job).where(Job.id == self.job_id, Job.status == "running")
                                          .values(progress=dict(self.base))).rowcount
        except TRANSIENT:  # progress is best effort; the fit goes on
            log.warning("job %s: could not write progress", self.job_id, exc_info=True)
            return
        if not written:
            raise JobStopped(f"job {self.job_id} was cancelled", cancelled=True)


def _finish_from(job: Job, cal: tables.Calibration, progress: dict[str, Any]) -> str:
    job.status, job.calibration_id, job.finished_at = cal.status, cal.id, utcnow()
    job.error = cal.error if cal.status == "failed" else None
    message = {"succeeded": f"calibration {cal.id} succeeded",
               "failed": f"calibration {cal.id} failed: {cal.error}",
               "skipped": "; ".join(cal.warnings or []) or "skipped"}[cal.status]
    job.progress = {**progress, "stage": "done", "message": message,
                    **({"evaluations": int(cal.nfev)} if cal.nfev is not None else {})}
    return job.status


def run_calibration_job(engine: Engine, job_id: int, *, worker: str | None = None, final_attempt: bool = True,
                        takeover: bool = True, settings: Settings | None = None,
                        on_progress: Callable[[int, float], None] | None = None) -> str:
    """Run job ``job_id`` (module docstring: claim, fit, finish); return the job's status afterwards.

    Parameters
    ----------
    engine : Engine
        The database.
    job_id : int
        The ``jobs`` row.
    worker : str, optional
        Name of the process running it (``progress.worker``; its heartbeat is the job's lease).
    final_attempt : bool
        When false, a transient error puts the job back to ``queued`` (a retry follows) instead of failing it.
    takeover : bool
        Run a job that is ``running`` under another worker's name. procrastinate guarantees one runner per
        queue job: True there. The in-process runner passes False: such a job is taken over only when its
        worker's heartbeat is older than ``worker_stalled_s`` (its lease expired).
    settings : Settings, optional
        For ``job_progress_interval_s``, ``worker_stalled_s``.
    on_progress : callable, optional
        Also called as ``on_progress(evaluations, chi_square)`` after every forward-model evaluation.

    Returns
    -------
    str
        ``succeeded``, ``failed``, ``skipped``; ``running`` when another live worker holds the job.

    Raises
    ------
    LookupError
        No job ``job_id``.
    Exception
        A :data:`TRANSIENT` error (after recording it on the job, for the caller to retry), or a bug (the job
        is failed first).
    """
    settings = settings or get_settings()
    worker = worker or default_worker_name()
    with session_scope(engine, write=True) as session:
        q = select(Job).where(Job.id == int(job_id))
        job = session.scalars(q if is_sqlite(engine) else q.with_for_update()).first()
        if job is None:
            raise LookupError(f"job {job_id} not found")
        if job.status in FINAL:
            return job.status
        holder = (job.progress or {}).get("worker")
        if (job.status == "running" and holder != worker and not takeover
                and worker_alive(session, holder, settings.worker_stalled_s)):
            return "running"
        try:
            request, trigger = request_of_job(job)
        except ValidationError as exc:  # a payload edited by hand: nothing to retry
            job.status, job.error, job.finished_at = "failed", f"invalid job request: {exc}", utcnow()
            return "failed"
        done = session.scalars(select(tables.Calibration).where(tables.Calibration.trigger == trigger)
                               .order_by(tables.Calibration.id).limit(1)).first()
        if done is not None:
            log.info("job %s: calibration %s already made by an earlier attempt", job.id, done.id)
            return _finish_from(job, done, dict(job.progress or {}))
        job.status, job.attempts = "running", int(job.attempts or 0) + 1
        job.started_at = job.started_at or utcnow()
        progress = {"stage": "starting", "worker": worker, "attempt": job.attempts, "evaluations": 0,
                    "updated_at": utcnow().isoformat(),
                    **({"recovered_from": holder} if holder and holder != worker else {})}
        job.progress, kind = progress, job.kind
    writer = _ProgressWriter(engine, int(job_id), dict(progress), settings.job_progress_interval_s, on_progress,
                             settings.calibration_time_limit_s)

    def record(status: str, error: str, stage: str = "done") -> None:
        """The job's outcome -- unless it is no longer running (cancelled meanwhile: that stays)."""
        values = {"status": status, "error": error, **({"finished_at": utcnow()} if status == "failed" else {})}
        with session_scope(engine, write=True) as session:
            session.execute(update(Job).where(Job.id == int(job_id), Job.status == "running").values(
                progress={**writer.base, "stage": stage, "message": error}, **values))

    try:
        cid = run_calibration(engine, request, writer, trigger=trigger, skip_if_unchanged=kind == "recalibration")
    except JobStopped as exc:
        if not exc.cancelled:
            record("failed", str(exc), "timed_out")
        log.info("job %s: %s", job_id, exc)
        return "failed"
    except ShimmyError as exc:  # the runs cannot be selected: a data error, not retried
        record("failed", str(exc))
        return "failed"
    except TRANSIENT as exc:
        with contextlib.suppress(*TRANSIENT):  # the database may be the transient problem
            message = f"{type(exc).__name__}: {exc}"
            if final_attempt:
                record("failed", f"gave up after a transient error: {message}")
            else:
                record("queued", f"attempt {progress['attempt']} failed: {message}; retrying", "retrying")
        raise
    except Exception as exc:
        record("failed", f"internal error: {type(exc).__name__}: {exc}")
        raise
    with session_scope(engine, write=True) as session:
        job = session.get(Job, int(job_id))
        cal = session.get(tables.Calibration, cid)
        if (job.progress or {}).get("stage") == CANCELLED:  # cancelled after the fit's last progress write
            job.calibration_id = cal.id
            job.progress = {**job.progress, "message": f"{job.progress.get('message')}; the fit had finished: "
                                                        f"calibration {cal.id} ({cal.status}) was kept"}
            return job.status
        return _finish_from(job, cal, writer.base)
