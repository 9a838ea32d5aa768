"""Stored calibrations read back: one by id or the latest of a gear, a page of them, the detail of one, its
stored fit result, and the measured-vs-predicted data and picture of its fit.

The REST API (:mod:`service.api.calibrations`) and the dashboard are adapters of these functions. A missing
calibration is a :class:`CalibrationNotFoundError` (a :class:`~service.errors.NotFoundError`); the picture of a
fit that did not succeed is refused with a :class:`~service.errors.ConflictError` (``calibration_not_succeeded``).
Writing calibrations (the request, the fit, the row) is :mod:`service.calibrations`, which re-exports the
lookups here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, object_session, selectinload

from calibration.fit import CalibrationResult, ParameterEstimate
from service import tables
from service.common import finite_or_none
from service.db import session_scope
from service.errors import ConflictError, NotFoundError


class CalibrationNotFoundError(NotFoundError, LookupError):
    """No calibration has that id (``field`` ``calibration_id``)."""


def latest_calibration(session: Session, gear: str, variant: str | None = None) -> tables.Calibration | None:
    """The newest succeeded calibration of ``gear`` (by id) under ``variant``, or None.

    ``variant`` None means the default variant of the gear's newest stored file, so that the fits of
    other readings (e.g. from :func:`service.calibrations.compare_variants`) do not silently become "latest".
    """
    c = tables.Calibration
    if variant is None:
        from service.gears import GearNotFoundError, find_version, load

        try:
            variant = load(find_version(session, gear)).variant
        except GearNotFoundError:
            variant = "paper"
    q = (select(c).where(c.gear_name == gear, c.status == "succeeded", c.variant == variant)
         .order_by(tables.Calibration.id.desc()).limit(1).options(selectinload(tables.Calibration.runs)))
    return session.scalars(q).first()


def get_calibration(session: Session, ident: int | str, gear: str | None = None) -> tables.Calibration:
    """A calibration by id, or ``latest`` (newest succeeded) of ``gear``; LookupError if there is none."""
    if str(ident) == "latest":
        if gear is None:
            raise LookupError("'latest' needs a gear")
        row = latest_calibration(session, gear)
        if row is None:
            raise LookupError(f"gear {gear!r} has no succeeded calibration yet")
        return row
    row = session.get(tables.Calibration, int(ident), options=[selectinload(tables.Calibration.runs)])
    if row is None:
        raise LookupError(f"calibration {ident} not found")
    if gear is not None and row.gear_name != gear:
        raise LookupError(f"calibration {ident} belongs to gear {row.gear_name!r}, not {gear!r}")
    return row


def result_of_row(row: tables.Calibration) -> CalibrationResult:
    """The stored :class:`~calibration.fit.CalibrationResult` of a succeeded calibration."""
    if row.status != "succeeded":
        raise LookupError(f"calibration {row.id} is {row.status}; predictions need a succeeded calibration")
    d = dict(row.result)
    d["parameters"] = {k: ParameterEstimate(**{**v, "stderr": v["stderr"]}) for k, v in d["parameters"].items()}
    for key in ("chisqr", "redchi", "aic", "bic"):
        d[key] = float("nan") if d.get(key) is None else d[key]
    # keys this version does not know (a result stored by a newer one, after a rollback) are ignored
    known = {f.name for f in dataclasses.fields(CalibrationResult)}
    return CalibrationResult(**{k: v for k, v in d.items() if k in known})


def summary(row: tables.Calibration) -> dict[str, Any]:
    """JSON description of a calibration row (what ``calibrations`` lists and the API returns)."""
    session = object_session(row)
    gear_row = session.get(tables.Gear, row.gear_id) if session is not None and row.gear_id is not None else None
    return {
        "id": row.id, "gear": row.gear_name, "gear_version": gear_row.version if gear_row is not None else None,
        "gear_sha256": row.gear_sha256, "status": row.status, "variant": row.variant, "varied": row.varied,
        "method": row.method, "posterior": row.posterior, "seed": row.seed, "runs": [cr.run_id for cr in row.runs],
        "feature_algorithm": row.feature_algorithm,
        "parameters": row.parameters, "redchi": row.redchi, "chisqr": row.chisqr, "aic": row.aic, "bic": row.bic,
        "nfev": row.nfev, "njev": (row.result or {}).get("njev"),
        "fit_statistics": (row.result or {}).get("fit_statistics"), "warnings": row.warnings, "error": row.error,
        "code_version": row.code_version,
        "wall_time": row.wall_time, "trigger": row.trigger, "created_at": row.created_at.isoformat(),
    }


def calibration_row(session: Session, calibration_id: int) -> tables.Calibration:
    """The calibration row ``calibration_id`` with its runs; :class:`CalibrationNotFoundError` if none."""
    row = session.get(tables.Calibration, calibration_id, options=[selectinload(tables.Calibration.runs)])
    if row is None:
        raise CalibrationNotFoundError(f"calibration {calibration_id} not found", field="calibration_id")
    return row


def list_page(session: Session, *, gear: str | None = None, status: str | None = None, limit: int = 50,
              offset: int = 0) -> dict[str, Any]:
    """A page of the calibrations of ``gear`` with ``status`` (None: any), newest first: ``{"items", "total",
    "limit", "offset"}`` with the :func:`summary` of each and the number matching."""
    C = tables.Calibration
    conds = [col == value for col, value in ((C.gear_name, gear), (C.status, status)) if value is not None]
    total = session.scalar(select(func.count()).select_from(C).where(*conds)) or 0
    rows = session.scalars(select(C).where(*conds).options(selectinload(C.runs)).order_by(C.id.desc())
                           .limit(limit).offset(offset)).all()
    return {"items": [summary(r) for r in rows], "total": total, "limit": limit, "offset": offset}


def detail(session: Session, calibration_id: int) -> dict[str, Any]:
    """Everything the fit of calibration ``calibration_id`` produced: its :func:`summary` with the correlations,
    residuals, identifiability, posterior (without its samples), the features left out, the ids of the jobs that
    produced it and its links; :class:`CalibrationNotFoundError` if none."""
    row = calibration_row(session, calibration_id)
    out = summary(row)
    res = dict(row.result or {})
    post = res.get("posterior")
    if isinstance(post, dict):
        post = {k: v for k, v in post.items() if k != "samples"}
    out.update({
        "correlation": res.get("correlation") or {}, "ndata": res.get("ndata"), "nvarys": res.get("nvarys"),
        "success": res.get("success"), "message": res.get("message"), "fixed": res.get("fixed") or {},
        "residuals": res.get("residuals") or [], "identifiability": res.get("identifiability") or {},
        "posterior": post, "left_out": res.get("left_out") or [],
        "jobs": list(session.scalars(select(tables.Job.id).where(tables.Job.calibration_id == row.id)
                                     .order_by(tables.Job.id))),
        "links": {"self": f"/api/v1/calibrations/{row.id}", "plot": f"/api/v1/calibrations/{row.id}/plot.png",
                  **({"predictions": f"/api/v1/predictions?gear={row.gear_name}&calibration={row.id}"
                      "&strut_outer_length=...&speed=..."} if row.status == "succeeded" else {})},
    })
    return out


def plot_data(session: Session, row: tables.Calibration) -> list[dict[str, Any]]:
    """Per run of a calibration: condition L1 [m], V [m/s], the measured features (the feature rows it used:
    f_d [Hz], A_d [m/s] with their standard uncertainties), the prediction, and the normalised residuals (of
    the primary features, and per channel)."""
    res = {int(r["run"]): r for r in (row.result or {}).get("residuals", []) if r.get("run") is not None}
    out = []
    for cr in row.runs:
        run = session.get(tables.Run, cr.run_id)
        feats = session.get(tables.Features, cr.features_id)
        r = res.get(int(cr.run_id), {})
        out.append({
            "run": cr.run_id, "strut_outer_length": run.strut_outer_length, "speed": run.speed,
            "measured": {k: finite_or_none(getattr(feats, k))
                         for k in ("frequency_hz", "frequency_std", "amplitude", "amplitude_std")},
            "predicted": r.get("predicted") or {},
            "residuals": {k: r.get(k) for k in ("frequency", "amplitude", "zeta")},
            "channels": r.get("channels") or [],  # every channel's per-feature residuals
        })
    return out


def plot_png(engine: Engine, calibration_id: int) -> bytes:
    """The measured-vs-predicted picture of calibration ``calibration_id`` (PNG bytes:
    :func:`service.plots.calibration.plot_calibration_fit` of :func:`plot_data`). Raises
    :class:`CalibrationNotFoundError`, or :class:`~service.errors.ConflictError` (``calibration_not_succeeded``)
    for a calibration that has no fit to draw."""
    from service.plots.calibration import figure_bytes, plot_calibration_fit

    with session_scope(engine) as session:
        row = calibration_row(session, calibration_id)
        if row.status != "succeeded":
            raise ConflictError(f"calibration {calibration_id} is {row.status}: it has no fit to draw",
                                code="calibration_not_succeeded", field="calibration_id")
        data = plot_data(session, row)
        title = (f"calibration {row.id} of {row.gear_name} ({row.variant} variant, {len(data)} runs): "
                 f"reduced χ² = {row.redchi:.3g}")
        fig = plot_calibration_fit(data, title=title, parameters=row.parameters)
    return figure_bytes(fig, "png")
