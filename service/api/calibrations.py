"""Calibrations: ``POST /calibrations`` (a job, 202), ``GET /calibrations``, ``GET /calibrations/{id}``, and the
measured-vs-predicted picture ``GET /calibrations/{id}/plot.png``.

``POST`` needs role **uploader** or above: the people who upload runs recalibrate on them (a fit is a few
seconds of CPU and adds an immutable row; it changes no data). The request is checked (gear with stored runs,
run ids of that gear, parameter names, variant, method) before a job is created, so a bad request is a 422
naming the field, not a failed job. The answer is 202 with the job and ``Location: /api/v1/jobs/{id}``; poll
that until ``status`` is ``succeeded`` / ``failed`` / ``skipped`` and follow ``calibration_id``.

A calibration row is written once, when its fit has ended: ``status`` here is ``succeeded``, ``failed`` (with
``error``) or ``skipped``; a calibration still running is a job.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, selectinload

from service import gears, tables
from service.api.deps import Principal, get_engine, get_session, id_path, offset_query, require_role
from service.api.errors import ApiError, error_responses
from service.api.jobs import JobOut, get_dispatcher, job_summary
from service.api.types import Page
from service.calibrations import CalibrationRequest, select_runs, summary
from service.common import finite_or_none
from service.db import session_scope
from service.jobs import QueueUnavailableError, get_job, submit_job
from service.plots.calibration import figure_bytes, plot_calibration_fit

router = APIRouter(tags=["calibrations"])


# ------------------------------------------------------------------------------------------- checks


def check_gear_known(engine: Engine, gear: str, *, field: str = "gear", status: int = 404) -> None:
    """``status`` (404) unless ``gear`` is registered (:func:`service.gears.resolve_gear`; a bundled gear not yet
    registered is registered on first use); the message lists the registered gears."""
    try:
        gears.resolve_gear(engine, gear)
    except gears.GearNotFoundError as exc:
        raise ApiError(status, "unknown_gear", str(exc), field=field) from None


# ------------------------------------------------------------------------------------------- models


#: The body of ``POST /calibrations``: the one request model (variant, method and ``vary`` are checked there).
CalibrationIn = CalibrationRequest


class CalibrationAccepted(BaseModel):
    """The job that will run the calibration."""

    job_id: int = Field(description="job id: poll `GET /api/v1/jobs/{job_id}`")
    status: str = Field(description="job status (`queued`)")
    location: str = Field(description="the job's URL")
    job: JobOut


class ParameterOut(BaseModel):
    """A fitted parameter."""

    value: float | None = Field(description="fitted value [SI unit of the parameter]")
    stderr: float | None = Field(description="standard error [same unit]; null when unavailable")


class CalibrationSummary(BaseModel):
    """A stored calibration (list view)."""

    model_config = ConfigDict(extra="allow")

    id: int
    gear: str
    gear_version: int | None = Field(None, description="the version of the gear file the runs were measured against")
    gear_sha256: str | None = Field(None, description="sha256 of that gear file [hex]")
    status: Literal["succeeded", "failed", "skipped"] = Field(description="outcome of the fit")
    variant: str
    varied: list[str] = Field(description="fitted parameter names")
    method: str
    posterior: bool
    seed: int
    runs: list[int] = Field(description="run ids used")
    feature_algorithm: str
    parameters: dict[str, ParameterOut] = Field(description="fitted values ± standard errors [SI units]")
    redchi: float | None = Field(description="reduced chi-square [-]")
    chisqr: float | None = Field(description="chi-square [-]")
    aic: float | None
    bic: float | None
    nfev: int | None = Field(description="forward-model evaluations [-]")
    njev: int | None = Field(None, description="analytic Jacobians (the peak fits' sensitivities x batched spectra) "
                                               "[-]; 0 or null: the Jacobian was a finite difference")
    fit_statistics: dict[str, Any] | None = Field(
        None, description="how probable chi-square is: `dof` (residuals - parameters), `p_value` and `redchi_range` "
        "(95 %) from chi-square with that dof, and with the runs' feature correlation `effective_dof`, "
        "`p_value_correlated`, `redchi_range_correlated`; `improbable` (`high`, `low` or null) and a `statement` "
        "in words; null for calibrations stored before it existed")
    warnings: list[str]
    error: str | None
    code_version: str
    wall_time: float = Field(description="fit wall time [s]")
    trigger: str = Field(description="who asked: `cli`, or `<api|schedule|bootstrap>/job/<id>`")
    created_at: datetime


class CalibrationPage(Page[CalibrationSummary]):
    """A page of calibrations, newest first."""

    total: int = Field(description="calibrations matching the filters [-]")
    limit: int  # no description: as the schema has always had it
    offset: int


class CalibrationDetail(CalibrationSummary):
    """A calibration with everything the fit produced."""

    correlation: dict[str, dict[str, float | None]] = Field(description="correlation matrix of the fitted "
                                                            "parameters [-]")
    ndata: int | None = Field(description="residuals in the fit [-]")
    nvarys: int | None = Field(description="fitted parameters [-]")
    success: bool | None = Field(description="the optimiser's convergence flag")
    message: str | None = Field(description="the optimiser's message")
    fixed: dict[str, float | None] = Field(description="calibrated coefficients held at the gear's values")
    residuals: list[dict[str, Any]] = Field(description="per run: normalised residuals (model − measured)/σ of "
                                            "`frequency`, `amplitude`, `zeta`, and the `predicted` features")
    identifiability: dict[str, Any] = Field(description="singular values of the weighted sensitivity matrix and, in "
                                            "words, the parameter combinations the data do and do not determine")
    posterior: dict[str, Any] | None = Field(description="posterior summary (without the raw samples), if sampled")
    left_out: list[dict[str, Any]] = Field(
        default_factory=list, description="the selected features the fit left out because they could not be read, "
        "each `{run, channel, role, feature, reason}` (e.g. `lateral.frequency`, `edge: no valid peak`); the "
        "channel's other features were used. Empty for calibrations stored before this list existed")
    jobs: list[int] = Field(description="ids of the jobs that produced it")
    links: dict[str, str]


# ------------------------------------------------------------------------------------------- routes


def _prepare(engine: Engine, body: CalibrationRequest) -> None:
    """422 naming the field unless the runs of ``body`` exist, belong to its gear and can determine the fit."""
    with session_scope(engine) as session:
        select_runs(session, body, enough=True)


@router.post("/calibrations", status_code=202, response_model=CalibrationAccepted,
             summary="Start a calibration (a job; role uploader)",
             responses=error_responses(401, 403, 422, 429, 503))
async def create_calibration(body: CalibrationIn, request: Request, response: Response,
                             _principal: Principal = Depends(require_role("uploader")),
                             engine: Engine = Depends(get_engine)) -> Any:
    """Fit the chosen coefficients to the stored runs' features, as a durable job.

    202 with the job (``Location: /api/v1/jobs/{id}``). 422 (naming the field) for an unknown method,
    variant or parameter, a gear without stored runs, run ids that do not exist or belong to another gear,
    or fewer runs than parameters + 1, ``posterior_steps`` above ``max_posterior_steps``. 429 ``queue_full`` when the
    key already has ``max_active_jobs_per_key`` jobs queued or running. 503 when the job
    queue cannot be reached (the job stays queued and is deferred again later). Needs role uploader or admin.
    """
    limit = request.app.state.settings.max_posterior_steps
    if body.posterior and body.posterior_steps > limit:
        raise ApiError(422, "too_many_posterior_steps", f"posterior_steps = {body.posterior_steps}: at most {limit} "
                       "(setting max_posterior_steps)", field="posterior_steps")
    await run_in_threadpool(_prepare, engine, body)
    dispatcher = await run_in_threadpool(get_dispatcher, request)
    try:
        job_id = await run_in_threadpool(lambda: submit_job(
            engine, dispatcher, body, kind="calibration", source="api", owner=_principal.key_id,
            max_active=request.app.state.settings.max_active_jobs_per_key))
    except QueueUnavailableError as exc:
        raise ApiError(503, "queue_unavailable", f"the job queue cannot be reached ({exc.__cause__.__class__.__name__})"
                       "; the job was recorded and will be deferred again", headers={"Retry-After": "60"}) from None
    job = await run_in_threadpool(get_job, engine, job_id)
    location = f"/api/v1/jobs/{job_id}"
    response.headers["Location"] = location
    return {"job_id": job_id, "status": job.status, "location": location, "job": job_summary(job)}


@router.get("/calibrations", response_model=CalibrationPage, summary="List calibrations",
            responses=error_responses(401, 403, 422))
def list_calibrations(gear: str | None = Query(None, max_length=200, pattern=f"^{gears.NAME_PATTERN}$",
                                              description="gear name"),
                      status: Literal["succeeded", "failed", "skipped"] | None = Query(None, description="outcome"),
                      limit: int = Query(50, ge=1, le=500, description="page size [-]"),
                      offset: int = offset_query("calibrations to skip [-]"),
                      _principal: Principal = Depends(require_role("reader")),
                      session: Session = Depends(get_session)) -> Any:
    """Calibrations matching the filters, newest first, with the total count."""
    C = tables.Calibration
    conds = [col == value for col, value in ((C.gear_name, gear), (C.status, status)) if value is not None]
    total = session.scalar(select(func.count()).select_from(C).where(*conds)) or 0
    rows = session.scalars(select(C).where(*conds).options(selectinload(C.runs)).order_by(C.id.desc())
                           .limit(limit).offset(offset)).all()
    return {"items": [summary(r) for r in rows], "total": total, "limit": limit, "offset": offset}


CalId = id_path("calibration id")


def _row(session: Session, cal_id: int) -> tables.Calibration:
    row = session.get(tables.Calibration, cal_id, options=[selectinload(tables.Calibration.runs)])
    if row is None:
        raise ApiError(404, "not_found", f"calibration {cal_id} not found", field="calibration_id")
    return row


def detail(session: Session, row: tables.Calibration) -> dict[str, Any]:
    """The :class:`CalibrationDetail` body of a calibration row."""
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


@router.get("/calibrations/{calibration_id}", response_model=CalibrationDetail,
            summary="One calibration (JSON; its coefficients, covariance or residuals as CSV or Parquet)",
            responses={200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}},
                             "description": "The calibration as JSON, or one of its tables"},
                       **error_responses(401, 403, 404, 422)})
def get_calibration_route(calibration_id: int = CalId,
                          format: Literal["json", "csv", "parquet"] = Query("json", description="`json`, or the "
                                                                            "table `table` as `csv` or `parquet`"),
                          table: Literal["coefficients", "covariance", "residuals"] = Query(
                              "coefficients", description="the table of `format=csv`/`parquet`: `coefficients` "
                              "(fitted ± stderr, and fixed), `covariance` (pairs of fitted ones) or `residuals` "
                              "(per run, channel and feature)"),
                          _principal: Principal = Depends(require_role("reader")),
                          session: Session = Depends(get_session)) -> Any:
    """Status, parameters ± standard errors, correlations, fit statistics (χ², reduced χ², AIC, BIC),
    per-run residuals, warnings and the identifiability report of a calibration; with `format=csv` one of its
    tables, with the columns of the client's `.to_frame(table)`."""
    body = detail(session, _row(session, calibration_id))
    if format == "json":
        return body
    from service import tables_export as tx

    cols, rows = tx.CALIBRATION_TABLES[table]
    return tx.table_response(cols, rows(body), format, f"calibration-{calibration_id}-{table}")


def plot_data(session: Session, row: tables.Calibration) -> list[dict[str, Any]]:
    """Per run of a calibration: condition, measured features (the feature rows it used), prediction, residuals."""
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


def _plot(engine: Engine, cal_id: int) -> bytes:
    with session_scope(engine) as session:
        row = _row(session, cal_id)
        if row.status != "succeeded":
            raise ApiError(409, "calibration_not_succeeded", f"calibration {cal_id} is {row.status}: it has no fit "
                           "to draw", field="calibration_id")
        data = plot_data(session, row)
        title = (f"calibration {row.id} of {row.gear_name} ({row.variant} variant, {len(data)} runs): "
                 f"reduced χ² = {row.redchi:.3g}")
        fig = plot_calibration_fit(data, title=title, parameters=row.parameters)
    return figure_bytes(fig, "png")


@router.get("/calibrations/{calibration_id}/plot.png", summary="Measured vs predicted features (PNG)",
            response_class=Response,
            responses={200: {"content": {"image/png": {}}, "description": "PNG picture"},
                       **error_responses(401, 403, 404, 409, 422)})
async def calibration_plot(request: Request, calibration_id: int = CalId,
                           _principal: Principal = Depends(require_role("reader")),
                           engine: Engine = Depends(get_engine)) -> Response:
    """Per run used: the measured dominant frequency and amplitude with ± 1 σ error bars against the calibrated
    model's prediction (by speed, one colour per strut length), and the normalised residuals of every feature.
    409 for a calibration that did not succeed."""
    from service.api._cache import calibration_store

    store = calibration_store(request)
    png = store.maps.get(("calibration-plot", calibration_id))
    if png is None:
        png = await run_in_threadpool(_plot, engine, calibration_id)
        store.maps.put(("calibration-plot", calibration_id), png)
    return Response(png, media_type="image/png", headers={"Cache-Control": "public, max-age=3600"})
