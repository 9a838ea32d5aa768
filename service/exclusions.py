"""Excluding a run from new calibrations, and including it again.

A run is never deleted nor edited: exclusion is an event recorded on the run row -- who (the API key's name, or
``cli`` for the command line), when (UTC) and why -- in ``runs.excluded_at`` / ``excluded_by`` /
``exclusion_reason`` (the current state) and appended to ``runs.exclusion_log`` (every exclude and include
event). An excluded run stays listed (``excluded: true``), keeps its samples and features, and the calibrations
that used it still name it (their ``calibration_runs`` rows and inputs hash are untouched); only
:func:`service.calibrations.select_runs` leaves it out of new calibrations (and refuses it when named).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Engine, select
from sqlalchemy.orm import selectinload

from service import tables
from service.db import session_scope
from service.errors import ConflictError, ServiceError
from service.ingest.queries import RunNotFoundError, run_summary
from service.tables import utcnow

#: Longest exclusion reason [characters].
MAX_REASON = 2000


class ExclusionError(ServiceError):
    """A run that does not exist (:class:`ExcludedRunNotFoundError`, ``code`` ``not_found``), or is already in the
    requested state (:class:`ExclusionConflictError`, ``conflict``); ``field`` is ``run_id``."""


class ExcludedRunNotFoundError(ExclusionError, RunNotFoundError):
    """The run to exclude or include does not exist."""


class ExclusionConflictError(ExclusionError, ConflictError):
    """The run is already excluded (to exclude), or not excluded (to include)."""


def _set(engine: Engine, run_id: int, *, exclude: bool, by: str, reason: str | None) -> dict[str, Any]:
    with session_scope(engine, write=True) as session:
        run = session.scalars(select(tables.Run).where(tables.Run.id == run_id).with_for_update()
                              .options(selectinload(tables.Run.features), selectinload(tables.Run.gear))
                              ).one_or_none()
        if run is None:
            raise ExcludedRunNotFoundError(f"run {run_id} not found", field="run_id")
        if exclude == (run.excluded_at is not None):
            state = (f"excluded since {run.excluded_at.isoformat()} by {run.excluded_by}: {run.exclusion_reason}"
                     if exclude else "included")
            raise ExclusionConflictError(f"run {run_id} is already {state}", field="run_id")
        now = utcnow()
        event = {"action": "exclude" if exclude else "include", "at": now.isoformat(), "by": by, "reason": reason}
        run.exclusion_log = [*(run.exclusion_log or []), event]
        run.excluded_at, run.excluded_by, run.exclusion_reason = (now, by, reason) if exclude else (None, None, None)
        session.flush()
        return run_summary(run)


def exclude_run(engine: Engine, run_id: int, reason: str, *, by: str) -> dict[str, Any]:
    """Mark run ``run_id`` excluded from new calibrations, with ``reason``, by ``by``; its new summary.

    Raises
    ------
    ExclusionError
        ``not_found``, or ``conflict`` when it is excluded already.
    ValueError
        An empty reason or one over :data:`MAX_REASON` characters.
    """
    reason = reason.strip()
    if not reason or len(reason) > MAX_REASON:
        raise ValueError(f"the reason must be 1 to {MAX_REASON} characters")
    return _set(engine, run_id, exclude=True, by=by, reason=reason)


def include_run(engine: Engine, run_id: int, *, by: str, reason: str | None = None) -> dict[str, Any]:
    """Include an excluded run again (the event is logged); its new summary. Raises :class:`ExclusionError`."""
    return _set(engine, run_id, exclude=False, by=by, reason=reason)
