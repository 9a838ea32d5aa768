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
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from service import calibration_queries, gears
from service.api.deps import (
    EngineDep,
    Id32,
    Reader,
    SessionDep,
    Uploader,
    offset_query,
)
from service.api.errors import ApiError, error_responses
from service.api.jobs import JobOut, get_dispatcher
from service.api.types import Page
from service.calibrations import CalibrationRequest
from service.jobs import QueueUnavailableError
from service.jobs.requests import start_calibration
from service.tables import CalibrationStatus

router = APIRouter(tags=["calibrations"])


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
    status: CalibrationStatus = Field(description="outcome of the fit")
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


@router.post("/calibrations", status_code=202, response_model=CalibrationAccepted,
             summary="Start a calibration (a job; role uploader)",
             responses=error_responses(401, 403, 422, 429, 503))
async def create_calibration(body: CalibrationIn, request: Request, response: Response,
                             _principal: Uploader,
                             engine: EngineDep) -> Any:
    """Fit the chosen coefficients to the stored runs' features, as a durable job.

    202 with the job (``Location: /api/v1/jobs/{id}``). 422 (naming the field) for an unknown method,
    variant or parameter, a gear without stored runs, run ids that do not exist or belong to another gear,
    or fewer runs than parameters + 1, ``posterior_steps`` above ``max_posterior_steps``. 429 ``queue_full`` when the
    key already has ``max_active_jobs_per_key`` jobs queued or running. 503 when the job
    queue cannot be reached (the job stays queued and is deferred again later). Needs role uploader or admin.
    """
    settings = request.app.state.settings
    try:
        job = await run_in_threadpool(lambda: start_calibration(
            engine, lambda: get_dispatcher(request), body, owner=_principal.key_id,
            max_active=settings.max_active_jobs_per_key, max_posterior_steps=settings.max_posterior_steps))
    except QueueUnavailableError as exc:  # infrastructure, not the request: 503 with Retry-After, no retry_after key
        raise ApiError(503, "queue_unavailable", f"the job queue cannot be reached ({exc.__cause__.__class__.__name__})"
                       "; the job was recorded and will be deferred again", headers={"Retry-After": "60"}) from None
    location = f"/api/v1/jobs/{job['id']}"
    response.headers["Location"] = location
    return {"job_id": job["id"], "status": job["status"], "location": location, "job": job}


@router.get("/calibrations", response_model=CalibrationPage, summary="List calibrations",
            responses=error_responses(401, 403, 422))
def list_calibrations(*, gear: str | None = Query(None, max_length=200, pattern=f"^{gears.NAME_PATTERN}$",
                                              description="gear name"),
                      status: CalibrationStatus | None = Query(None, description="outcome"),
                      limit: int = Query(50, ge=1, le=500, description="page size [-]"),
                      offset: int = offset_query("calibrations to skip [-]"),
                      _principal: Reader,
                      session: SessionDep) -> Any:
    """Calibrations matching the filters, newest first, with the total count."""
    return calibration_queries.list_page(session, gear=gear, status=status, limit=limit, offset=offset)


CalId = Annotated[Id32, Path(description="calibration id")]


@router.get("/calibrations/{calibration_id}", response_model=CalibrationDetail,
            summary="One calibration (JSON; its coefficients, covariance or residuals as CSV or Parquet)",
            responses={200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}},
                             "description": "The calibration as JSON, or one of its tables"},
                       **error_responses(401, 403, 404, 422)})
def get_calibration_route(*, calibration_id: CalId,
                          format: Literal["json", "csv", "parquet"] = Query("json", description="`json`, or the "
                                                                            "table `table` as `csv` or `parquet`"),
                          table: Literal["coefficients", "covariance", "residuals"] = Query(
                              "coefficients", description="the table of `format=csv`/`parquet`: `coefficients` "
                              "(fitted ± stderr, and fixed), `covariance` (pairs of fitted ones) or `residuals` "
                              "(per run, channel and feature)"),
                          _principal: Reader,
                          session: SessionDep) -> Any:
    """Status, parameters ± standard errors, correlations, fit statistics (χ², reduced χ², AIC, BIC),
    per-run residuals, warnings and the identifiability report of a calibration; with `format=csv` one of its
    tables, with the columns of the client's `.to_frame(table)`."""
    body = calibration_queries.detail(session, calibration_id)
    if format == "json":
        return body
    from service import tables_export as tx

    cols, rows = tx.CALIBRATION_TABLES[table]
    return tx.table_response(cols, rows(body), format, f"calibration-{calibration_id}-{table}")


@router.get("/calibrations/{calibration_id}/plot.png", summary="Measured vs predicted features (PNG)",
            response_class=Response,
            responses={200: {"content": {"image/png": {}}, "description": "PNG picture"},
                       **error_responses(401, 403, 404, 409, 422)})
async def calibration_plot(request: Request, calibration_id: CalId,
                           _principal: Reader,
                           engine: EngineDep) -> Response:
    """Per run used: the measured dominant frequency and amplitude with ± 1 σ error bars against the calibrated
    model's prediction (by speed, one colour per strut length), and the normalised residuals of every feature.
    409 for a calibration that did not succeed."""
    from service.api._compute import calibration_store

    store = calibration_store(request)
    png = store.maps.get(("calibration-plot", calibration_id))
    if png is None:
        png = await run_in_threadpool(calibration_queries.plot_png, engine, calibration_id)
        store.maps.put(("calibration-plot", calibration_id), png)
    return Response(png, media_type="image/png", headers={"Cache-Control": "public, max-age=3600"})
