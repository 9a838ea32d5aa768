"""The PostgreSQL backend: procrastinate (its tables in the schema ``procrastinate``, migration 0004).

Tasks (queue ``shimmylab``): ``shimmylab.calibrate(job_id)`` runs :func:`~service.jobs.execute.run_calibration_job`
(``lock`` per gear, so that calibrations of one gear run one after the other -- this also keeps "skipped"
honest); periodic every ``schedule_tick_s``: ``shimmylab.schedule_tick`` (due schedules; jobs whose defer was
lost) and ``shimmylab.recover_stalled`` (the jobs of a worker without a procrastinate heartbeat for
``worker_stalled_s`` are retried on another worker). ``shimmylab worker`` (:func:`run_worker`) runs them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import TYPE_CHECKING, Any

from sqlalchemy import Engine, select, update
from sqlalchemy.engine import URL, make_url

from service.db import is_sqlite, session_scope
from service.jobs.execute import TRANSIENT, default_worker_name, forget_worker, heartbeat, run_calibration_job
from service.jobs.requests import Dispatcher
from service.jobs.schedules import schedule_tick
from service.settings import Settings, get_settings
from service.tables import Job, utcnow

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
#: A queued job without a queue entry this old is deferred again by the schedule tick [s].
ORPHAN_AFTER_S = 60.0


class QueueUnavailableError(ConnectionError):
    """The job queue (PostgreSQL) cannot be reached: the job stays ``queued`` and is deferred again later."""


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
    """Defers jobs to procrastinate and records the queue job id; the API process runs no job.

    Without ``app``, its own app is built and opened at the first defer, and closed by :meth:`stop`; an ``app``
    passed in is open and owned by the caller (a worker).
    """

    mode = "procrastinate"

    def __init__(self, engine: Engine, settings: Settings | None = None, app: procrastinate.App | None = None
                 ) -> None:
        self.engine = engine
        self.settings = settings or get_settings()
        self.app = app
        self._owned = app is None
        self._opened = app is not None
        self._lock = threading.Lock()

    def start(self) -> QueueDispatcher:
        """Nothing to start: the connection opens at the first :meth:`submit`."""
        return self

    def submit(self, job_id: int, gear: str) -> None:
        """Defer job ``job_id`` (task ``shimmylab.calibrate``, lock per gear); store ``jobs.queue_job_id``.

        Raises :class:`QueueUnavailableError` when the queue cannot be reached.
        """
        import procrastinate.exceptions
        import psycopg

        try:
            with self._lock:
                if not self._opened:
                    self.app = self.app or build_queue_app(self.engine, self.settings)
                    self.app.open()
                    self._opened = True
            task = self.app.tasks[TASK_CALIBRATE]
            queue_id = task.configure(lock=f"shimmylab-gear:{gear}", queue=QUEUE).defer(job_id=int(job_id))
        except (procrastinate.exceptions.ConnectorException, psycopg.Error, *TRANSIENT) as exc:
            raise QueueUnavailableError(f"{type(exc).__name__}: {exc}") from exc
        with session_scope(self.engine, write=True) as session:
            session.execute(update(Job).where(Job.id == int(job_id)).values(queue_job_id=int(queue_id)))

    def stop(self) -> None:
        """Close the queue connections (if opened)."""
        with self._lock:
            if self._owned and self._opened and self.app is not None:
                with contextlib.suppress(Exception):
                    self.app.close()
                self._opened = False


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
        except TRANSIENT:
            log.warning("job %s: could not be deferred again", job_id, exc_info=True)
    return out


async def recover_stalled(app: procrastinate.App, stalled_s: float) -> list[int]:
    """Retry the procrastinate jobs of workers without a heartbeat for ``stalled_s`` (a killed worker's jobs);
    returns their queue job ids. The retried task re-claims the ``running`` job row."""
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


def build_queue_app(engine: Engine, settings: Settings | None = None, *, worker_name: str | None = None
                    ) -> procrastinate.App:
    """The procrastinate :class:`~procrastinate.App` of shimmylab on ``engine``'s PostgreSQL database.

    ``shimmylab.calibrate`` is retried ``job_retries`` times with exponential backoff ``job_retry_wait_s ** n``,
    on :data:`~service.jobs.execute.TRANSIENT` and queue errors only. The app is not opened here.
    """
    import procrastinate
    import procrastinate.exceptions

    settings = settings or get_settings()
    if is_sqlite(engine):
        raise ValueError("procrastinate needs PostgreSQL; on SQLite jobs run in-process (InProcessRunner)")
    name = worker_name or default_worker_name()
    connector = procrastinate.PsycopgConnector(conninfo=procrastinate_conninfo(engine.url), min_size=1,
                                               max_size=max(4, settings.worker_concurrency + 2))
    app = procrastinate.App(connector=connector)
    tick_cron = f"* * * * * */{settings.schedule_tick_s}"
    retry = procrastinate.RetryStrategy(max_attempts=settings.job_retries, exponential_wait=settings.job_retry_wait_s,
                                        retry_exceptions=(*TRANSIENT, procrastinate.exceptions.ConnectorException))

    @app.task(name=TASK_CALIBRATE, queue=QUEUE, pass_context=True, retry=retry)
    def calibrate_task(context: procrastinate.JobContext, job_id: int) -> str:
        final = int(context.job.attempts or 0) >= settings.job_retries
        try:
            return run_calibration_job(engine, job_id, worker=name, final_attempt=final, takeover=True,
                                       settings=settings)
        except LookupError:
            log.warning("queue job %s: shimmylab job %s does not exist", context.job.id, job_id)
            return "missing"

    @app.periodic(cron=tick_cron, periodic_id="schedules")
    @app.task(name=TASK_SCHEDULE_TICK, queue=QUEUE, queueing_lock="shimmylab-schedule-tick")
    def schedule_tick_task(timestamp: int) -> list[int]:
        dispatcher = QueueDispatcher(engine, settings, app)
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
            except TRANSIENT:  # keep beating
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
