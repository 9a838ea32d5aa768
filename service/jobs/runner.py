"""The SQLite backend: :class:`InProcessRunner`, jobs in the API process, with the ``jobs`` table as the queue.

Why not procrastinate here: procrastinate has no SQLite connector, and its ``procrastinate.testing.
InMemoryConnector`` keeps jobs in a Python dict of one process ("for testing only": jobs are lost when the
process ends), which would drop the durability the ``jobs`` table gives. So on SQLite the job table itself is
the queue, and the runner is two threads:

- **jobs**: runs the oldest active job, one at a time (SQLite has one writer and a fit is CPU-bound): a
  ``queued`` one, or a ``running`` one whose worker's heartbeat is older than ``worker_stalled_s`` (its
  lease expired: the process was killed). While the oldest active job is held by a live worker it waits, so
  an interrupted job is resumed first, before younger jobs. It polls every ``worker_heartbeat_s`` and wakes
  at once on :meth:`InProcessRunner.submit`. A :data:`~service.jobs.execute.TRANSIENT` error is retried
  after ``job_retry_wait_s ** n`` seconds, up to ``job_retries`` times;
- **heartbeat**: ``workers.seen_at`` every ``worker_heartbeat_s`` (the lease of its running job), and the
  schedules every ``schedule_tick_s``.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import datetime

from sqlalchemy import Engine, func, select

from service.db import session_scope
from service.jobs.execute import (
    TRANSIENT,
    default_worker_name,
    forget_worker,
    heartbeat,
    run_calibration_job,
    worker_alive,
)
from service.jobs.requests import ACTIVE
from service.jobs.schedules import schedule_tick
from service.settings import Settings, get_settings
from service.tables import Job

log = logging.getLogger("shimmylab.jobs")


class InProcessRunner:
    """Jobs in this process on SQLite (module docstring). ``start()`` / ``stop()``; run one per database."""

    mode = "in-process"

    def __init__(self, engine: Engine, settings: Settings | None = None, name: str | None = None) -> None:
        self.engine = engine
        self.settings = settings or get_settings()
        self.name = name or default_worker_name("serve")
        self.current: int | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> InProcessRunner:
        """Start the job and heartbeat threads (interrupted jobs are resumed by the job thread)."""
        if not self._threads:
            self._stop.clear()
            heartbeat(self.engine, self.name)
            for target, label in ((self._work, "jobs"), (self._beat, "heartbeat")):
                thread = threading.Thread(target=target, name=f"shimmylab-{label}", daemon=True)
                thread.start()
                self._threads.append(thread)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop taking jobs; wait up to ``timeout`` s for the running one (it is resumed at the next start)."""
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout)
        self._threads = []
        forget_worker(self.engine, self.name)

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return bool(self._threads) and not self._stop.is_set()

    def submit(self, job_id: int, gear: str = "") -> None:
        """Wake the job thread (the job is already in the ``jobs`` table, which is the queue)."""
        self._wake.set()

    def next_job(self) -> int | None:
        """The oldest active job when it is queued or its lease expired; None when there is none, or when a
        live worker holds it."""
        with session_scope(self.engine) as session:
            rows = session.execute(select(Job.id, Job.status, Job.progress).where(Job.status.in_(ACTIVE))
                                   .order_by(Job.id).limit(1)).all()
            for job_id, status, progress in rows:
                holder = (progress or {}).get("worker")
                if status == "queued" or holder == self.name or not worker_alive(
                        session, holder, self.settings.worker_stalled_s):
                    return int(job_id)
        return None

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until no job is active (queued or running) and none runs here (tests); False on timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with session_scope(self.engine) as session:
                active = session.scalar(select(func.count()).select_from(Job).where(Job.status.in_(ACTIVE)))
            if self.current is None and not active:
                return True
            time.sleep(0.05)
        return False

    def tick(self, now: datetime | None = None) -> list[int]:
        """Heartbeat and due schedules; returns the new recalibration jobs."""
        try:
            heartbeat(self.engine, self.name)
            return schedule_tick(self.engine, self, now)
        except TRANSIENT:
            log.warning("in-process schedule tick failed", exc_info=True)
            return []

    def _work(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            try:
                job_id = self.next_job()
            except TRANSIENT:
                log.warning("cannot read the jobs table", exc_info=True)
                job_id = None
            if job_id is None:
                self._wake.wait(self.settings.worker_heartbeat_s)
                continue
            self.current = job_id
            try:
                self._run(job_id)
            finally:
                self.current = None

    def _run(self, job_id: int) -> None:
        retries = self.settings.job_retries
        for attempt in range(retries + 1):
            try:
                status = run_calibration_job(self.engine, job_id, worker=self.name, takeover=False,
                                             final_attempt=attempt >= retries, settings=self.settings)
                log.info("job %s: %s", job_id, status)
                return
            except LookupError:
                log.warning("job %s vanished", job_id)
                return
            except TRANSIENT:
                log.warning("job %s: attempt %d failed", job_id, attempt + 1, exc_info=True)
                if attempt >= retries or self._stop.wait(float(self.settings.job_retry_wait_s) ** (attempt + 1)):
                    return
            except Exception:  # noqa: BLE001 - a bug: the job is failed (run_calibration_job); keep the thread
                log.exception("job %s failed on an internal error", job_id)
                return

    def _beat(self) -> None:
        last_tick = time.monotonic()
        while not self._stop.wait(self.settings.worker_heartbeat_s):
            try:
                heartbeat(self.engine, self.name)
            except TRANSIENT:
                log.warning("heartbeat failed", exc_info=True)
            if time.monotonic() - last_tick >= self.settings.schedule_tick_s:
                last_tick = time.monotonic()
                self.tick()
