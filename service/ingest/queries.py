"""Queries of stored runs: a run with its gear and features, its raw samples (checked), the current
features row, and the JSON summary of a run."""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload

from calibration import features
from service import tables
from service.errors import NotFoundError


class RunNotFoundError(NotFoundError, LookupError):
    """No run has that id (``field`` ``run_id``); a :class:`LookupError` too, as it always was."""


def load_run(session: Session, run_id: int) -> tables.Run:
    """A run with its gear, features and channels loaded (not its samples); :class:`RunNotFoundError` if none."""
    run = session.scalars(select(tables.Run).where(tables.Run.id == run_id)
                          .options(selectinload(tables.Run.features), selectinload(tables.Run.gear),
                                   selectinload(tables.Run.channels))).one_or_none()
    if run is None:
        raise RunNotFoundError(f"run {run_id} not found", field="run_id")
    return run


def load_samples(session: Session, run_id: int) -> tuple[np.ndarray, tables.Run]:
    """(samples as stored [the run's unit], run); the samples' sha256 is checked."""
    run = load_run(session, run_id)
    raw = session.get(tables.RawSamples, run_id)
    if raw is None:
        raise LookupError(f"run {run_id} has no raw samples")
    if hashlib.sha256(raw.data).hexdigest() != raw.sha256:
        raise ValueError(f"raw samples of run {run_id} fail their sha256 check")
    return raw.array(), run


def current_features(run: tables.Run) -> tables.Features | None:
    """The run's features of the current algorithm version, else its newest features row."""
    rows = list(run.features)
    for row in reversed(rows):
        if row.algorithm_version == features.ALGORITHM_VERSION:
            return row
    return rows[-1] if rows else None


def run_summary(run: tables.Run) -> dict[str, Any]:
    """JSON-serialisable description of a run: condition, record, features, flags, and its channels (
    role, position, record, features per channel; ``channel_rule`` says how the records were mapped)."""
    feats = current_features(run)
    return {
        "run_id": run.id, "label": run.label, "gear": run.gear.name if run.gear else None,
        "gear_version": run.gear.version if run.gear else None,
        "strut_outer_length": run.strut_outer_length, "speed": run.speed, "load": run.load, "p_L": run.p_L,
        "p_R": run.p_R, "z_m": run.z_m, "quantity": run.quantity, "unit": run.unit, "si_scale": run.si_scale,
        "sampling_rate": run.sampling_rate, "n_samples": run.n_samples, "duration": run.duration,
        "start_time": run.start_time.isoformat() if run.start_time else None, "operator": run.operator,
        "notes": run.notes, "source_filename": run.source_filename, "source_format": run.source_format,
        "source_sha256": run.source_sha256, "record_number": run.record_number,
        "defaults": list((run.metadata_json or {}).get("defaults", [])),
        "features": feats.summary() if feats is not None else None,
        "flags": list(feats.flags) if feats is not None else [],
        "excluded": run.excluded_at is not None,
        "exclusion": ({"at": run.excluded_at.isoformat(), "by": run.excluded_by, "reason": run.exclusion_reason}
                      if run.excluded_at is not None else None),
        "channels": [c.summary() for c in run.channels],
        "channel_rule": ((run.metadata_json or {}).get("channels") or {}).get("rule", "single"),
        "rim_radius": ((run.metadata_json or {}).get("bench") or {}).get("rim_radius"),
        "mains_frequency": ((run.metadata_json or {}).get("bench") or {}).get("mains_frequency"),
    }


def list_runs(session: Session) -> list[dict[str, Any]]:
    """Summaries of every run, by id."""
    runs = session.scalars(select(tables.Run).order_by(tables.Run.id)
                           .options(selectinload(tables.Run.features), selectinload(tables.Run.gear),
                                    selectinload(tables.Run.channels))).all()
    return [run_summary(r) for r in runs]
