"""Durable calibration jobs: on demand (``calibration``) and scheduled (``recalibration``).

A job is a ``jobs`` row (:class:`service.tables.Job`) that moves ``queued`` -> ``running`` -> ``succeeded`` /
``failed`` / ``skipped``; its payload is a :class:`~service.calibrations.CalibrationRequest`. One function runs
it on both backends, :func:`~service.jobs.execute.run_calibration_job`. Modules:

- :mod:`~service.jobs.requests`: job rows (create, read, the payload, :class:`Dispatcher`);
- :mod:`~service.jobs.execute`: the job function, what is retried (``TRANSIENT``), worker heartbeats;
- :mod:`~service.jobs.schedules`: cron expressions and the tick that defers due recalibrations;
- :mod:`~service.jobs.runner`: SQLite, :class:`InProcessRunner` (jobs in the ``serve`` process);
- :mod:`~service.jobs.queue`: PostgreSQL, procrastinate (:class:`QueueDispatcher`, ``shimmylab worker``).

What each backend guarantees
----------------------------
Both:

- **durability**: a job is a row before anything runs it; it survives restarts of every process;
- **delivery**: at least once: a job whose process died is run again (its ``attempts`` + 1). The calibration
  row is written once, whole, at the end of the fit, and a job re-run after its calibration was written is
  finished from that row (its ``trigger``), so a job makes one calibration -- unless a live worker lost its
  lease (no heartbeat for ``worker_stalled_s`` while still fitting), when two may be written;
- **retries**: only infrastructure errors (``execute.TRANSIENT``: database or network) are retried, ``job_retries``
  times, after ``job_retry_wait_s ** n`` seconds (exponential backoff). A calibration that fails on its data
  (a :class:`~calibration.errors.ShimmyError`, a diverging simulation's ``FloatingPointError``, a singular
  covariance) fails at once with a ``failed`` calibration row saying why; a bug fails the job at once;
- **schedules**: a due cron defers one recalibration per gear (none while one is active), checked every
  ``schedule_tick_s``; a recalibration whose inputs are unchanged since the last success, or since a failure
  after it, records ``skipped`` without fitting.

SQLite (:class:`InProcessRunner`, in ``shimmylab serve``; one process per database): one job at a time, in
id order. Stalled-job recovery by lease: a ``running`` job whose worker's heartbeat (``workers.seen_at``,
every ``worker_heartbeat_s``) is older than ``worker_stalled_s`` is resumed first, before younger jobs --
after a kill and restart within ``worker_stalled_s + worker_heartbeat_s`` (40 s by default). A backoff runs
in the job thread; a restart retries at once.

PostgreSQL (procrastinate, ``shimmylab worker``, any number): ``worker_concurrency`` jobs per worker, one at a
time per gear (a procrastinate lock). Backoff by procrastinate's ``scheduled_at``. Stalled-job recovery:
queue jobs of a worker without a procrastinate heartbeat for ``worker_stalled_s`` are retried by the periodic
``recover_stalled`` task of any live worker (and at worker start). Schedule ticks of several workers enqueue
once (row locks, ``SKIP LOCKED``); a job whose defer was lost is deferred again after ``ORPHAN_AFTER_S``.

Lifecycle (the app's lifespan): ``dispatcher = make_dispatcher(engine, settings).start()``, then
``submit_job(engine, dispatcher, request)``, and ``dispatcher.stop()`` at shutdown.
"""

from __future__ import annotations

from sqlalchemy import Engine

from service.db import is_sqlite
from service.jobs.queue import QueueDispatcher, QueueUnavailableError
from service.jobs.requests import Dispatcher, create_job, get_job, submit_job
from service.jobs.runner import InProcessRunner
from service.settings import Settings

__all__ = ["Dispatcher", "InProcessRunner", "QueueDispatcher", "QueueUnavailableError", "create_job", "get_job",
           "make_dispatcher", "submit_job"]


def make_dispatcher(engine: Engine, settings: Settings | None = None) -> InProcessRunner | QueueDispatcher:
    """The dispatcher for ``engine``, not started: an :class:`InProcessRunner` on SQLite, else a
    :class:`QueueDispatcher`. ``start()`` it (returns itself), ``stop()`` it at shutdown."""
    return InProcessRunner(engine, settings) if is_sqlite(engine) else QueueDispatcher(engine, settings)
