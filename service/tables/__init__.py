"""Database tables (SQLAlchemy 2 typed ORM): gears, runs, raw samples, features.

The schema is created and changed only by the Alembic migrations in ``migrations/`` (``shimmylab db
upgrade``); the application never calls ``create_all``. Rows that results depend on are never edited in
place: a run, its samples and its features are written once, in one transaction, and later work
(calibrations) refers to them by id.

Units are SI unless a column says otherwise; the raw samples are kept exactly as the file gave them,
in the file's unit (``runs.unit``), with ``runs.si_scale`` converting them to SI.

Modules, one per group of tables (every class is importable from here, e.g. ``tables.Run``):

- :mod:`~service.tables.base`: the declarative :class:`Base` (constraint naming convention), ``JSONType``;
- :mod:`~service.tables.runs`: ``Gear``, ``Run``, ``RawSamples``, ``RunChannel``, ``Features``;
- :mod:`~service.tables.calibrations`: ``Calibration``, ``CalibrationRun``;
- :mod:`~service.tables.access`: ``ApiKey``, ``RevokedSession``;
- :mod:`~service.tables.jobs`: ``Job``, ``Schedule``, ``Worker``.
"""

from service.common import UTCDateTime, utcnow
from service.tables.access import ApiKey, RevokedSession
from service.tables.base import NAMING_CONVENTION, Base, JSONType
from service.tables.calibrations import CALIBRATION_STATUSES, Calibration, CalibrationRun, CalibrationStatus
from service.tables.jobs import JOB_STATUSES, Job, JobStatus, Schedule, Worker
from service.tables.runs import Features, Gear, RawSamples, Run, RunChannel

__all__ = [
    "CALIBRATION_STATUSES", "JOB_STATUSES", "NAMING_CONVENTION", "ApiKey", "Base", "Calibration", "CalibrationRun",
    "CalibrationStatus", "Features", "Gear", "JSONType", "Job", "JobStatus", "RawSamples", "RevokedSession", "Run",
    "RunChannel", "Schedule", "UTCDateTime", "Worker", "utcnow",
]
