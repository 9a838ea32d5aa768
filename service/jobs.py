"""Durable calibration jobs: on demand (``calibration``) and scheduled (``recalibration``).

A job is a ``jobs`` row (:class:`service.tables.Job`) that moves ``queued`` -> ``running`` -> ``succeeded`` /
``failed`` / ``skipped``. One function runs it wherever it runs, :func:`run_calibration_job`:

1. **claim** (one write transaction): a finished job is left alone (idempotent); a job that already produced
   its calibration -- a process died between writing the calibration and finishing the job -- is finished
   from that calibration, not fitted again. The produced calibration is found by its ``trigger``,
   ``<source>/job/<id>`` (:func:`job_trigger`). Otherwise the job becomes ``running``, ``attempts`` + 1;
2. **fit**: :func:`service.calibrations.run_calibration` (``skip_if_unchanged`` for a recalibration: no new
   runs since the gear's last calibration -> a ``skipped`` calibration row). Its progress callback writes
   ``jobs.progress`` at most every ``job_progress_interval_s``. The calibration row is written once, whole,
   at the end, so a job that dies mid-fit leaves no partial calibration;
3. **finish**: ``status`` from the calibration row (``succeeded`` / ``failed`` / ``skipped``), with
   ``calibration_id``. A failure in the data (:class:`~calibration.errors.ShimmyError`: no usable runs, a fit
   error) fails the job at once; any other exception (the database went away) is transient: the job goes
   back to ``queued`` with the error noted and the exception propagates for a retry with exponential backoff,
   until the last attempt fails it.

Where jobs run:

- **PostgreSQL**: on procrastinate (:func:`build_queue_app`), ``shimmylab worker``. Task ``shimmylab.calibrate``
  (retries with backoff, ``lock`` per gear so that calibrations of one gear run one after the other -- this
  also keeps "skipped" honest); periodic ``shimmylab.schedule_tick`` (reads ``schedules``, defers due
  recalibrations, re-defers jobs whose defer was lost) and ``shimmylab.recover_stalled`` (jobs of a worker
  without a procrastinate heartbeat for ``worker_stalled_s`` are retried: a killed worker's calibration
  runs again on another worker), every ``schedule_tick_s``. Workers also heartbeat ``workers.seen_at``
  (``/health``). procrastinate's tables live in the PostgreSQL schema ``procrastinate`` (migration 0004).
- **SQLite** (the embedded default): :class:`InProcessRunner`, a one-thread executor in the API process started
  by the app's lifespan, with the same schedule check on a timer, and recovery of the jobs a dead process
  left ``queued`` or ``running`` at start-up.

The API and the CLI submit with :func:`submit_job` through a :class:`Dispatcher` (:func:`open_dispatcher`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import queue
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import TYPE_CHECKING, Any, Protocol

from sqlalchemy import Engine, func, select, update
from sqlalchemy.engine import URL, make_url

from calibration.errors import ShimmyError
from calibration.fit import DEFAULT_VARY
from service import tables
from service.calibrations import CalibrationRequest, run_calibration
from service.db import is_sqlite, session_scope
from service.settings import Settings, get_settings
from service.tables import Job, Schedule, Worker, utcnow

if TYPE_CHECKING:  # pragma: no cover
    import procrastinate

log = logging.getLogger("shimmylab.jobs")

#: PostgreSQL schema of procrastinate's tables and functions (created by migration 0004).
PROCRASTINATE_SCHEMA = "procrastinate"
#: procrastinate queue of every shimmylab task.
QUEUE = "shimmylab"
TASK_CALIBRATE = "shimmylab.calibrate"
TASK_SCHEDULE_TICK = "shimmylab.schedule_tick"
TASK_RECOVER = "shimmylab.recover_stalled"
#: Job kinds and final states.
KINDS = ("calibration", "recalibration")
FINAL = ("succeeded", "failed", "skipped")
ACTIVE = ("queued", "running")
#: Who asked for a job (the calibration's ``trigger`` prefix).
SOURCES = ("api", "schedule", "bootstrap", "cli")
#: A queued job without a queue entry this old is deferred again by the schedule tick [s].
ORPHAN_AFTER_S = 60.0


def _aware(dt: datetime | None) -> datetime | None:
    """SQLite gives naive datetimes back: they are UTC."""
    if dt is None:
        return None
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


def default_worker_name(kind: str = "worker") -> str:
    """``<kind>:<host>:<pid>``, e.g. ``worker:lab-1:4242`` (``serve`` for the in-process runner)."""
    return f"{kind}:{socket.gethostname()}:{os.getpid()}"


# ------------------------------------------------------------------------------------------------
# requests and job rows


def request_to_json(req: CalibrationRequest | Mapping[str, Any], source: str = "api") -> dict[str, Any]:
    """The JSON stored in ``jobs.request``: the :class:`CalibrationRequest` fields and ``source``."""
    d = dict(req.__dict__) if isinstance(req, CalibrationRequest) else dict(req)
    if "gear" not in d:
        raise ValueError("a calibration request needs a gear")
    runs = d.get("runs")
    out = {
        "gear": str(d["gear"]),
        "runs": None if runs is None else sorted({int(r) for r in runs}),
        "vary": list(d.get("vary") or DEFAULT_VARY),
        "variant": str(d.get("variant") or "paper"),
        "method": str(d.get("method") or "least_squares"),
        "global_start": bool(d.get("global_start", False)),
        "posterior": bool(d.get("posterior", False)),
        "posterior_steps": int(d.get("posterior_steps") or 300),
        "seed": int(d.get("seed") or 0),
        "use_zeta": bool(d.get("use_zeta", True)),
        "start": dict(d["start"]) if d.get("start") else None,
        "bounds": {k: [float(v[0]), float(v[1])] for k, v in d["bounds"].items()} if d.get("bounds") else None,
        "source": str(d.get("source") or source),
    }
    if out["source"] not in SOURCES:
        raise ValueError(f"source {out['source']!r}: expected one of {', '.join(SOURCES)}")
    return out


def job_trigger(job_id: int, source: str) -> str:
    """The ``calibrations.trigger`` of the calibration job ``job_id`` produces: ``<source>/job/<id>``."""
    return f"{source}/job/{int(job_id)}"


def request_of_job(job: Job) -> CalibrationRequest:
    """The :class:`CalibrationRequest` a job runs (its trigger names the job)."""
    d = dict(job.request or {})
    source = d.pop("source", "api")
    bounds = d.get("bounds")
    return CalibrationRequest(
        gear=job.gear_name, runs=d.get("runs"), vary=tuple(d.get("vary") or DEFAULT_VARY),
        variant=d.get("variant") or "paper", method=d.get("method") or "least_squares",
        global_start=bool(d.get("global_start")), posterior=bool(d.get("posterior")),
        posterior_steps=int(d.get("posterior_steps") or 300), seed=int(d.get("seed") or 0),
        use_zeta=bool(d.get("use_zeta", True)), start=d.get("start") or None,
        bounds={k: (float(v[0]), float(v[1])) for k, v in bounds.items()} if bounds else None,
        trigger=job_trigger(job.id, source))


def create_job(engine: Engine, request: CalibrationRequest | Mapping[str, Any], *, kind: str = "calibration",
               source: str = "api") -> int:
    """Insert a ``queued`` job for ``request``; return its id (nothing runs it yet: see :func:`submit_job`)."""
    if kind not in KINDS:
        raise ValueError(f"job kind {kind!r}: expected one of {', '.join(KINDS)}")
    body = request_to_json(request, source)
    with session_scope(engine, write=True) as session:
        job = Job(kind=kind, gear_name=body["gear"], status="queued", request=body, attempts=0,
                  progress={"stage": "queued"}, created_at=utcnow())
        session.add(job)
        session.flush()
        return int(job.id)


def get_job(engine: Engine, job_id: int) -> Job:
    """The job row ``job_id`` (detached); LookupError when there is none."""
    with session_scope(engine) as session:
        job = session.get(Job, int(job_id))
        if job is None:
            raise LookupError(f"job {job_id} not found")
        return job


def job_summary(job: Job) -> dict[str, Any]:
    """JSON description of a job (what ``GET /jobs/{id}`` returns)."""
    def iso(dt: datetime | None) -> str | None:
        dt = _aware(dt)
        return dt.isoformat() if dt else None

    progress = dict(job.progress or {})
    return {
        "id": job.id, "kind": job.kind, "gear": job.gear_name, "status": job.status,
        "calibration_id": job.calibration_id, "error": job.error, "attempts": job.attempts,
        "progress": progress, "message": progress.get("message"), "request": job.request,
        "queue_job_id": job.queue_job_id, "created_at": iso(job.created_at), "started_at": iso(job.started_at),
        "finished_at": iso(job.finished_at),
    }


# ------------------------------------------------------------------------------------------------
# the job function


class _ProgressWriter:
    """The fit's progress callback: ``jobs.progress`` updated at most every ``interval`` seconds."""

    def __init__(self, engine: Engine, job_id: int, base: dict[str, Any], interval: float) -> None:
        self.engine = engine
        self.job_id = job_id
        self.base = base
        self.interval = interval
        self.last = -math.inf

    def write(self, **fields: Any) -> None:
        self.base.update(fields, updated_at=utcnow().isoformat())
        try:
            with session_scope(self.engine, write=True) as session:
                session.execute(update(Job).where(Job.id == self.job_id).values(progress=dict(self.base)))
        except Exception:  # noqa: BLE001 - progress is best effort; the fit goes on
            log.warning("job %s: could not write progress", self.job_id, exc_info=True)

    def __call__(self, n: int, chi2: float) -> None:
        now = time.monotonic()
        if now - self.last < self.interval:
            return
        self.last = now
        self.write(stage="fitting", evaluations=int(n), chisqr=float(chi2) if math.isfinite(chi2) else None)


def _calibration_of_job(session: Any, job: Job) -> tables.Calibration | None:
    source = (job.request or {}).get("source", "api")
    q = (select(tables.Calibration).where(tables.Calibration.trigger == job_trigger(job.id, source))
         .order_by(tables.Calibration.id).limit(1))
    return session.scalars(q).first()


def _finish_from(job: Job, cal: tables.Calibration, progress: dict[str, Any]) -> None:
    job.status = cal.status
    job.calibration_id = cal.id
    job.error = cal.error if cal.status == "failed" else None
    job.finished_at = utcnow()
    message = {"succeeded": f"calibration {cal.id} succeeded",
               "failed": f"calibration {cal.id} failed: {cal.error}",
               "skipped": "; ".join(cal.warnings or []) or "skipped"}[cal.status]
    job.progress = {**progress, "stage": "done", "message": message,
                    **({"evaluations": int(cal.nfev)} if cal.nfev is not None else {})}


def _worker_alive(session: Any, name: str | None, stalled_s: float) -> bool:
    if not name:
        return False
    row = session.get(Worker, name)
    return row is not None and _aware(row.seen_at) >= utcnow() - timedelta(seconds=stalled_s)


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
        Name of the process running it (stored in ``progress.worker``).
    final_attempt : bool
        When false, a transient error puts the job back to ``queued`` (a retry follows) instead of failing it.
    takeover : bool
        Run a job that is ``running`` under another worker's name. procrastinate guarantees one runner per
        queue job (a stalled job is retried only after its worker's heartbeat stopped): True there. The
        in-process runner passes False unless that worker's heartbeat is stale.
    settings : Settings, optional
        For ``job_progress_interval_s``, ``worker_stalled_s``.
    on_progress : callable, optional
        Also called as ``on_progress(evaluations, chi_square)`` after every forward-model evaluation
        (``shimmylab serve`` prints it).

    Returns
    -------
    str
        ``succeeded``, ``failed``, ``skipped``; ``running`` when another live worker holds the job.

    Raises
    ------
    LookupError
        No job ``job_id``.
    Exception
        A transient error, after recording it on the job (re-raised so that the caller retries).
    """
    settings = settings or get_settings()
    worker = worker or default_worker_name()
    with session_scope(engine, write=True) as session:
        q = select(Job).where(Job.id == int(job_id))
        if not is_sqlite(engine):
            q = q.with_for_update()
        job = session.scalars(q).first()
        if job is None:
            raise LookupError(f"job {job_id} not found")
        if job.status in FINAL:
            return job.status
        progress = dict(job.progress or {})
        holder = progress.get("worker")
        if (job.status == "running" and holder != worker and not takeover
                and _worker_alive(session, holder, settings.worker_stalled_s)):
            return "running"
        done = _calibration_of_job(session, job)
        if done is not None:
            _finish_from(job, done, progress)
            log.info("job %s: calibration %s already made by an earlier attempt", job.id, done.id)
            return job.status
        job.status = "running"
        job.attempts = int(job.attempts or 0) + 1
        job.started_at = job.started_at or utcnow()
        progress = {"stage": "starting", "worker": worker, "attempt": job.attempts, "evaluations": 0,
                    "updated_at": utcnow().isoformat()}
        if holder and holder != worker:
            progress["recovered_from"] = holder
        job.progress = progress
        request = request_of_job(job)
        kind = job.kind
    writer = _ProgressWriter(engine, int(job_id), dict(progress), settings.job_progress_interval_s)

    def report(n: int, chi2: float) -> None:
        writer(n, chi2)
        if on_progress is not None:
            on_progress(n, chi2)

    try:
        cid = run_calibration(engine, request, report, skip_if_unchanged=kind == "recalibration")
    except ShimmyError as exc:
        _fail(engine, job_id, str(exc), writer.base)
        return "failed"
    except Exception as exc:
        message = f"{type(exc).__name__}: {exc}"
        if final_attempt:
            _fail(engine, job_id, f"gave up after a transient error: {message}", writer.base)
        else:
            _requeue(engine, job_id, message, writer.base)
        raise
    with session_scope(engine, write=True) as session:
        job = session.get(Job, int(job_id))
        cal = session.get(tables.Calibration, cid)
        _finish_from(job, cal, writer.base)
        return job.status


def _fail(engine: Engine, job_id: int, error: str, progress: dict[str, Any]) -> None:
    with session_scope(engine, write=True) as session:
        session.execute(update(Job).where(Job.id == int(job_id)).values(
            status="failed", error=error, finished_at=utcnow(),
            progress={**progress, "stage": "done", "message": error}))


def _requeue(engine: Engine, job_id: int, error: str, progress: dict[str, Any]) -> None:
    try:
        with session_scope(engine, write=True) as session:
            session.execute(update(Job).where(Job.id == int(job_id)).values(
                status="queued", error=f"attempt {progress.get('attempt', '?')} failed: {error}; retrying",
                progress={**progress, "stage": "retrying", "message": error}))
    except Exception:  # noqa: BLE001 - the database may be the transient problem
        log.warning("job %s: could not record the failed attempt", job_id, exc_info=True)


# ------------------------------------------------------------------------------------------------
# dispatch


class Dispatcher(Protocol):
    """Something that runs queued jobs: :class:`InProcessRunner` (SQLite) or :class:`QueueDispatcher`."""

    #: ``in-process`` or ``procrastinate``.
    mode: str

    def submit(self, job_id: int, gear: str) -> None:
        """Arrange for job ``job_id`` (of gear ``gear``) to be run."""


def submit_job(engine: Engine, dispatcher: Dispatcher, request: CalibrationRequest | Mapping[str, Any], *,
               kind: str = "calibration", source: str = "api") -> int:
    """Create a job for ``request`` and hand it to ``dispatcher``; return the job id.

    When the hand-over fails (the queue is unreachable) the job stays ``queued`` and the error propagates;
    the schedule tick defers such orphans again after :data:`ORPHAN_AFTER_S`.
    """
    job_id = create_job(engine, request, kind=kind, source=source)
    gear = request_to_json(request, source)["gear"]
    dispatcher.submit(job_id, gear)
    return job_id


# ------------------------------------------------------------------------------------------------
# schedules


def validate_cron(expression: str) -> str:
    """Check a cron expression (UTC); return it normalised (single spaces).

    Five fields (minute hour day-of-month month day-of-week), optionally a sixth for seconds (as
    procrastinate's periodic tasks), or an alias such as ``@hourly``.

    Raises
    ------
    ValueError
        With the reason, e.g. ``minute field: 61 is out of range 0-59``.
    """
    from croniter import croniter

    expr = " ".join(str(expression or "").split())
    if not expr:
        raise ValueError("empty cron expression: expected 5 fields, e.g. '0 3 * * *' (03:00 UTC daily)")
    if not expr.startswith("@"):
        n = len(expr.split(" "))
        if n not in (5, 6):
            raise ValueError(f"{expr!r} has {n} fields: expected 5 (minute hour day month weekday), "
                             "or 6 with seconds last")
    try:
        it = croniter(expr, datetime(2026, 1, 1, tzinfo=UTC))
        it.get_next(datetime)
    except Exception as exc:  # croniter's CroniterError family and ValueError/KeyError for bad tokens
        raise ValueError(f"{expr!r}: {exc}") from None
    return expr


def cron_previous(expression: str, now: datetime) -> datetime:
    """The latest fire time of ``expression`` at or before ``now`` (UTC)."""
    from croniter import croniter

    now = _aware(now)
    it = croniter(expression, now + timedelta(microseconds=1))
    return _aware(it.get_prev(datetime))


def cron_next(expression: str, now: datetime) -> datetime:
    """The first fire time of ``expression`` after ``now`` (UTC)."""
    from croniter import croniter

    return _aware(croniter(expression, _aware(now)).get_next(datetime))


def schedule_summary(row: Schedule, now: datetime | None = None) -> dict[str, Any]:
    """JSON description of a schedule (with its next fire time)."""
    now = now or utcnow()
    last = _aware(row.last_enqueued_at)
    return {"gear": row.gear_name, "cron": row.cron, "enabled": row.enabled, "request": row.request or {},
            "updated_at": _aware(row.updated_at).isoformat() if row.updated_at else None,
            "last_enqueued_at": last.isoformat() if last else None,
            "next_run_at": cron_next(row.cron, now).isoformat() if row.enabled else None}


def schedule_tick(engine: Engine, dispatcher: Dispatcher | None, now: datetime | None = None) -> list[int]:
    """Defer the due recalibrations; return the new job ids.

    A schedule is due when its cron fired after both its last enqueue and its last change (a new schedule
    does not fire for times before it was set). A gear with a recalibration already queued or running gets
    no second one (it fires on the next tick after that one ended). The new job and ``last_enqueued_at`` are
    written in one transaction; on PostgreSQL the schedule rows are locked (``SKIP LOCKED``), so concurrent
    ticks of several workers enqueue once.
    """
    now = _aware(now) or utcnow()
    created: list[tuple[int, str]] = []
    with session_scope(engine, write=True) as session:
        q = select(Schedule).where(Schedule.enabled.is_(True)).order_by(Schedule.gear_name)
        if not is_sqlite(engine):
            q = q.with_for_update(skip_locked=True)
        for sch in session.scalars(q).all():
            try:
                fired = cron_previous(sch.cron, now)
            except Exception:  # noqa: BLE001 - a cron stored by hand may be invalid: skip it, say so
                log.warning("schedule of %s: invalid cron %r", sch.gear_name, sch.cron)
                continue
            reference = max(t for t in (_aware(sch.last_enqueued_at), _aware(sch.updated_at),
                                        datetime.min.replace(tzinfo=UTC)) if t is not None)
            if fired <= reference:
                continue
            busy = session.scalar(select(func.count()).select_from(Job).where(
                Job.gear_name == sch.gear_name, Job.kind == "recalibration", Job.status.in_(ACTIVE)))
            if busy:
                continue
            body = request_to_json({**(sch.request or {}), "gear": sch.gear_name, "runs": None,
                                    "source": "schedule"}, "schedule")
            job = Job(kind="recalibration", gear_name=sch.gear_name, status="queued", request=body, attempts=0,
                      progress={"stage": "queued", "message": f"scheduled by cron {sch.cron!r} at {fired.isoformat()}"},
                      created_at=now)
            session.add(job)
            session.flush()
            sch.last_enqueued_at = now
            created.append((int(job.id), sch.gear_name))
    for job_id, gear in created:
        log.info("schedule of %s: recalibration job %s deferred", gear, job_id)
        if dispatcher is not None:
            try:
                dispatcher.submit(job_id, gear)
            except Exception:  # noqa: BLE001 - the orphan sweep defers it later
                log.warning("job %s: could not be handed over; it stays queued", job_id, exc_info=True)
    return [j for j, _ in created]


def heartbeat(engine: Engine, name: str, now: datetime | None = None) -> None:
    """Record that worker ``name`` is alive (``workers.seen_at``; ``/health`` reads it)."""
    now = now or utcnow()
    with session_scope(engine, write=True) as session:
        row = session.get(Worker, name)
        if row is None:
            session.add(Worker(name=name, seen_at=now))
        else:
            row.seen_at = now


def forget_worker(engine: Engine, name: str) -> None:
    """Remove worker ``name``'s heartbeat row (clean shutdown)."""
    with contextlib.suppress(Exception), session_scope(engine, write=True) as session:
        row = session.get(Worker, name)
        if row is not None:
            session.delete(row)


# ------------------------------------------------------------------------------------------------
# SQLite: in-process


class InProcessRunner:
    """Jobs in the API process (SQLite): one worker thread, the schedule check on a timer, start-up recovery.

    One thread because SQLite has one writer and a calibration is CPU-bound; jobs run in submission order.
    A transient error is retried in the same thread after ``job_retry_wait_s ** n`` seconds, up to
    ``job_retries`` times. At :meth:`start`, jobs left ``queued``, or ``running`` under a process whose
    heartbeat stopped, are run again (the calibration row is written only at the end, so nothing is
    duplicated). Run one ``serve`` process per SQLite database.
    """

    mode = "in-process"

    def __init__(self, engine: Engine, settings: Settings | None = None, name: str | None = None) -> None:
        self.engine = engine
        self.settings = settings or get_settings()
        self.name = name or default_worker_name("serve")
        self._queue: queue.Queue[tuple[int, bool] | None] = queue.Queue()
        self._pending: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.current: int | None = None

    # lifecycle
    def start(self) -> InProcessRunner:
        """Start the worker and timer threads and recover interrupted jobs."""
        if self._threads:
            return self
        heartbeat(self.engine, self.name)
        for target, label in ((self._work, "jobs"), (self._timer, "schedule")):
            t = threading.Thread(target=target, name=f"shimmylab-{label}", daemon=True)
            t.start()
            self._threads.append(t)
        self.sweep(recover=True)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop taking jobs; wait up to ``timeout`` s for the running one (it is recovered at the next start)."""
        self._stop.set()
        self._queue.put(None)
        for t in self._threads:
            t.join(timeout)
        self._threads = []
        forget_worker(self.engine, self.name)

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return bool(self._threads) and not self._stop.is_set()

    # dispatch
    def submit(self, job_id: int, gear: str = "", *, takeover: bool = False) -> None:
        """Queue job ``job_id`` on the worker thread (a job already queued here is not queued twice)."""
        with self._lock:
            if job_id in self._pending:
                return
            self._pending.add(job_id)
        self._queue.put((int(job_id), takeover))

    def sweep(self, recover: bool = False) -> list[int]:
        """Queue the jobs nobody runs: ``queued`` ones not queued here, and (``recover``) ``running`` ones whose
        worker's heartbeat stopped. Returns their ids."""
        found: list[tuple[int, bool]] = []
        with session_scope(self.engine) as session:
            rows = session.execute(select(Job.id, Job.status, Job.progress).where(Job.status.in_(ACTIVE))
                                   .order_by(Job.id)).all()
            for job_id, status, progress in rows:
                if status == "queued":
                    found.append((int(job_id), False))
                elif recover:
                    holder = (progress or {}).get("worker")
                    if holder != self.name and not _worker_alive(session, holder, self.settings.worker_stalled_s):
                        found.append((int(job_id), True))
        out = []
        for job_id, takeover in found:
            with self._lock:
                known = job_id in self._pending or job_id == self.current
            if not known:
                self.submit(job_id, takeover=takeover)
                out.append(job_id)
        return out

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until no job is queued or running here (tests, bootstrap); False on timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if not self._pending and self.current is None:
                    return True
            time.sleep(0.02)
        return False

    # threads
    def _work(self) -> None:
        while not self._stop.is_set():
            item = self._queue.get()
            if item is None:
                return
            job_id, takeover = item
            with self._lock:
                self.current = job_id
                self._pending.discard(job_id)
            try:
                self._run(job_id, takeover)
            finally:
                with self._lock:
                    self.current = None

    def _run(self, job_id: int, takeover: bool) -> None:
        retries = self.settings.job_retries
        for attempt in range(retries + 1):
            try:
                status = run_calibration_job(self.engine, job_id, worker=self.name, takeover=takeover,
                                             final_attempt=attempt >= retries, settings=self.settings)
                log.info("job %s: %s", job_id, status)
                return
            except LookupError:
                log.warning("job %s vanished", job_id)
                return
            except Exception:  # noqa: BLE001 - recorded on the job by run_calibration_job
                log.warning("job %s: attempt %d failed", job_id, attempt + 1, exc_info=True)
                if attempt >= retries or self._stop.wait(float(self.settings.job_retry_wait_s) ** (attempt + 1)):
                    return
                takeover = True

    def _timer(self) -> None:
        period = float(self.settings.schedule_tick_s)
        while not self._stop.wait(period):
            self.tick()

    def tick(self, now: datetime | None = None) -> list[int]:
        """One timer round: heartbeat, due schedules, orphaned jobs. Returns the new recalibration jobs."""
        new: list[int] = []
        try:
            heartbeat(self.engine, self.name)
            new = schedule_tick(self.engine, self, now)
            self.sweep(recover=True)
        except Exception:  # noqa: BLE001 - keep the timer alive
            log.warning("in-process schedule tick failed", exc_info=True)
        return new


# ------------------------------------------------------------------------------------------------
# PostgreSQL: procrastinate


def procrastinate_conninfo(url: str | URL) -> str:
    """libpq conninfo of a SQLAlchemy PostgreSQL URL, with ``search_path`` = procrastinate's schema, public."""
    from psycopg.conninfo import make_conninfo

    u = make_url(url) if isinstance(url, str) else url
    kw: dict[str, Any] = {"host": u.host, "port": u.port, "dbname": u.database, "user": u.username,
                          "password": u.password}
    for key, value in u.query.items():
        kw[key] = value if isinstance(value, str) else value[-1]
    kw = {k: str(v) for k, v in kw.items() if v is not None}
    options = f"-c search_path={PROCRASTINATE_SCHEMA},public"
    kw["options"] = f"{kw['options']} {options}" if kw.get("options") else options
    return make_conninfo(**kw)


class QueueDispatcher:
    """Defers jobs to procrastinate (task ``shimmylab.calibrate``, lock per gear) and records the queue job id."""

    mode = "procrastinate"

    def __init__(self, engine: Engine, app: procrastinate.App) -> None:
        self.engine = engine
        self.app = app

    def submit(self, job_id: int, gear: str) -> None:
        """Defer job ``job_id``; store the procrastinate job id in ``jobs.queue_job_id``."""
        task = self.app.tasks[TASK_CALIBRATE]
        queue_id = task.configure(lock=f"shimmylab-gear:{gear}", queue=QUEUE).defer(job_id=int(job_id))
        with session_scope(self.engine, write=True) as session:
            session.execute(update(Job).where(Job.id == int(job_id)).values(queue_job_id=int(queue_id)))

    def close(self) -> None:
        """Close the queue connections."""
        with contextlib.suppress(Exception):
            self.app.close()


def sweep_orphans(engine: Engine, dispatcher: Dispatcher, older_than_s: float = ORPHAN_AFTER_S) -> list[int]:
    """Defer again the ``queued`` jobs that never reached the queue (``queue_job_id`` NULL, older than
    ``older_than_s``): an API process that died between creating a job and deferring it."""
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    with session_scope(engine) as session:
        rows = session.execute(select(Job.id, Job.gear_name).where(
            Job.status == "queued", Job.queue_job_id.is_(None), Job.created_at < cutoff)).all()
    out = []
    for job_id, gear in rows:
        try:
            dispatcher.submit(int(job_id), gear)
            out.append(int(job_id))
        except Exception:  # noqa: BLE001
            log.warning("job %s: could not be deferred again", job_id, exc_info=True)
    return out


async def recover_stalled(app: procrastinate.App, stalled_s: float) -> list[int]:
    """Retry the procrastinate jobs of workers without a heartbeat for ``stalled_s`` (a killed worker's jobs);
    returns their queue job ids. The retried ``shimmylab.calibrate`` job re-runs :func:`run_calibration_job`,
    which re-claims the ``running`` job row."""
    stalled = await app.job_manager.get_stalled_jobs(seconds_since_heartbeat=stalled_s)
    out = []
    for job in stalled:
        try:
            await app.job_manager.retry_job(job)
            out.append(int(job.id))
            log.warning("recovered stalled queue job %s (%s) of a worker without heartbeat", job.id, job.task_name)
        except Exception:  # noqa: BLE001 - another worker may have retried it first
            log.info("stalled queue job %s: not retried", job.id, exc_info=True)
    return out


@dataclass
class WorkerState:
    """Mutable state shared by the tasks of one worker process."""

    name: str


def build_queue_app(engine: Engine, settings: Settings | None = None, *, worker_name: str | None = None
                    ) -> procrastinate.App:
    """The procrastinate :class:`~procrastinate.App` of shimmylab on ``engine``'s PostgreSQL database.

    Tasks (queue ``shimmylab``): ``shimmylab.calibrate(job_id)`` -- :func:`run_calibration_job` with
    ``job_retries`` retries, exponential backoff ``job_retry_wait_s ** n``; periodic every ``schedule_tick_s``:
    ``shimmylab.schedule_tick`` (:func:`schedule_tick`, :func:`sweep_orphans`) and
    ``shimmylab.recover_stalled`` (:func:`recover_stalled`). The app is not opened here.
    """
    import procrastinate

    settings = settings or get_settings()
    if is_sqlite(engine):
        raise ValueError("procrastinate needs PostgreSQL; on SQLite jobs run in-process (InProcessRunner)")
    state = WorkerState(name=worker_name or default_worker_name())
    connector = procrastinate.PsycopgConnector(conninfo=procrastinate_conninfo(engine.url), min_size=1,
                                               max_size=max(4, settings.worker_concurrency + 2))
    app = procrastinate.App(connector=connector)
    tick_cron = f"* * * * * */{settings.schedule_tick_s}"

    @app.task(name=TASK_CALIBRATE, queue=QUEUE, pass_context=True,
              retry=procrastinate.RetryStrategy(max_attempts=settings.job_retries,
                                                exponential_wait=settings.job_retry_wait_s))
    def calibrate_task(context: procrastinate.JobContext, job_id: int) -> str:
        final = int(context.job.attempts or 0) >= settings.job_retries
        try:
            return run_calibration_job(engine, job_id, worker=state.name, final_attempt=final, takeover=True,
                                       settings=settings)
        except LookupError:
            log.warning("queue job %s: shimmylab job %s does not exist", context.job.id, job_id)
            return "missing"

    @app.periodic(cron=tick_cron, periodic_id="schedules")
    @app.task(name=TASK_SCHEDULE_TICK, queue=QUEUE, queueing_lock="shimmylab-schedule-tick")
    def schedule_tick_task(timestamp: int) -> list[int]:
        dispatcher = QueueDispatcher(engine, app)
        new = schedule_tick(engine, dispatcher, datetime.fromtimestamp(timestamp, UTC) if timestamp else None)
        sweep_orphans(engine, dispatcher)
        return new

    @app.periodic(cron=tick_cron, periodic_id="stalled")
    @app.task(name=TASK_RECOVER, queue=QUEUE, queueing_lock="shimmylab-recover-stalled")
    async def recover_task(timestamp: int) -> list[int]:
        return await recover_stalled(app, settings.worker_stalled_s)

    del calibrate_task, schedule_tick_task, recover_task
    return app


async def run_worker(engine: Engine, settings: Settings | None = None, *, name: str | None = None,
                     on_ready: Callable[[str], None] | None = None) -> None:
    """Run one procrastinate worker until SIGINT/SIGTERM: the shimmylab tasks, periodic ticks, heartbeats.

    Besides procrastinate's own heartbeat (``procrastinate_workers``), ``workers.seen_at`` of ``name`` is
    refreshed every ``worker_heartbeat_s`` (``/health``). Stalled jobs of dead workers are retried at start.
    """
    settings = settings or get_settings()
    name = name or default_worker_name()
    app = build_queue_app(engine, settings, worker_name=name)
    await asyncio.to_thread(heartbeat, engine, name)

    async def beat() -> None:
        while True:
            await asyncio.sleep(settings.worker_heartbeat_s)
            try:
                await asyncio.to_thread(heartbeat, engine, name)
            except Exception:  # noqa: BLE001 - keep beating
                log.warning("heartbeat failed", exc_info=True)

    async with app.open_async():
        await recover_stalled(app, settings.worker_stalled_s)
        beater = asyncio.create_task(beat())
        if on_ready is not None:
            on_ready(name)
        try:
            await app.run_worker_async(
                queues=[QUEUE], name=name, concurrency=settings.worker_concurrency,
                update_heartbeat_interval=settings.worker_heartbeat_s,
                stalled_worker_timeout=settings.worker_stalled_s, install_signal_handlers=True,
                fetch_job_polling_interval=min(5.0, float(settings.schedule_tick_s)))
        finally:
            beater.cancel()
            with contextlib.suppress(BaseException):
                await beater
            await asyncio.to_thread(forget_worker, engine, name)


def open_dispatcher(engine: Engine, settings: Settings | None = None) -> Dispatcher:
    """The dispatcher for ``engine``: a started :class:`InProcessRunner` on SQLite, else a
    :class:`QueueDispatcher` on an opened (synchronous) procrastinate app. Close with :func:`close_dispatcher`."""
    settings = settings or get_settings()
    if is_sqlite(engine):
        return InProcessRunner(engine, settings).start()
    app = build_queue_app(engine, settings)
    app.open()
    return QueueDispatcher(engine, app)


def close_dispatcher(dispatcher: Dispatcher | None) -> None:
    """Stop an :class:`InProcessRunner` / close a :class:`QueueDispatcher`."""
    if isinstance(dispatcher, InProcessRunner):
        dispatcher.stop()
    elif isinstance(dispatcher, QueueDispatcher):
        dispatcher.close()
