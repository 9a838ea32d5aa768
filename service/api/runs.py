"""Bench runs: upload (``POST /runs``), list and filter, one run, its spectrum and each channel's (JSON or PNG),
exclusion; the samples downloads are in :mod:`service.api.samples`, the models in :mod:`service.api.run_models`
(re-exported here). Each route calls one use case of :mod:`service.runs` (or :mod:`service.exclusions`).

Units: SI throughout (m, m/s, N, Hz, s).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import AliasChoices, BaseModel, ConfigDict, Field
from starlette.requests import ClientDisconnect

from service import gears
from service import runs as domain
from service.api._multipart import receive_upload
from service.api.deps import EngineDep, Id32, Principal, Reader, SessionDep, SettingsDep, Uploader, single_query_values
from service.api.errors import ApiError, error_responses, stored_responses
from service.api.run_models import ChannelSpectrumOut, ExclusionIn, InspectOut, RunOut, RunPage, SpectrumOut, UploadOut
from service.common import MAX_ID
from service.exclusions import exclude_run as exclude
from service.exclusions import include_run as include
from service.ingest import IngestError, RunMetadata, ingest
from service.runs import STRUT_LENGTH_TOL, RunFilter
from service.settings import Settings

router = APIRouter(tags=["runs"], dependencies=[Depends(single_query_values)])


# ------------------------------------------------------------------------------------------- upload

def _upload_schema() -> dict[str, Any]:
    """The multipart request body of ``POST /runs``: the file and the fields of :class:`RunMetadata` (the model
    that validates them), ``gear`` a registered gear's name (:func:`service.runs.resolve_gear_name`)."""
    schema = RunMetadata.model_json_schema()
    props: dict[str, Any] = {"file": {"type": "string", "format": "binary", "description": "the record: UFF 58 / 58b, "
                                      "or CSV / TXT (time,value or one value column with `sampling_rate`)"}}
    for name, prop in schema["properties"].items():
        prop = {k: v for k, v in prop.items() if k not in ("title", "default")}
        options = [p for p in prop.pop("anyOf", []) if p.get("type") != "null"]  # a form field is absent, not null
        prop.update(options[0] if len(options) == 1 else {"anyOf": options} if options else {})
        props[name] = prop
    props["gear"] = {"type": "string", "pattern": f"^{gears.NAME_PATTERN}$", "maxLength": 200,
                     "description": "gear name: a registered gear (`GET /api/v1/gears`); its latest version is used"}
    props["channels"] = {"type": "string", "description": "channel mapping of a multi-record file as JSON: "
                         '[{"record": 1, "role": "lateral", "position": 0.08}, {"record": 2, "role": "torsion", '
                         '"position": 0.05}], or by scan point [{"point": 7, "role": "lateral", "position": 0.08}] '
                         "(the point's vibrometer time record; reference records and spectra are refused); role "
                         "lateral / torsion / other; position [m]: z_m below the clamp, or r from the steering axis; "
                         "default: one record, or the file's geometry (dataset 15/2411 in the clamp frame; "
                         "`POST /runs/inspect` lists the records)"}
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["file", *schema["required"]], "properties": props}}}}}


async def _receive(request: Request, principal: Principal, settings: Settings) -> Any:
    """The multipart upload of a request, after the uploader's rate limit (429 with Retry-After past it)."""
    wait = request.app.state.upload_limiter.acquire(f"key:{principal.key_id}")
    if wait > 0:
        retry = max(1, math.ceil(wait))
        raise ApiError(429, "rate_limited", f"too many uploads: over {settings.upload_rate_limit_per_minute} per "
                       f"minute; retry in {retry} s", headers={"Retry-After": str(retry)}, extra={"retry_after": retry})
    try:
        return await receive_upload(request, file_field="file", max_file_bytes=settings.max_upload_bytes,
                                    chunk_bytes=settings.upload_chunk_bytes, tmp_dir=settings.upload_tmp_dir)
    except ClientDisconnect:
        raise ApiError(400, "client_disconnected", "the client went away during the upload") from None


@router.post(
    "/runs", response_model=UploadOut, status_code=201, summary="Upload a bench record",
    openapi_extra=_upload_schema(),
    responses=stored_responses(UploadOut, "The same bytes and metadata were uploaded before: the existing run",
                               "Stored: the new run (Location header)", 400, 401, 403, 413, 415, 422, 429),
)
async def upload_run(request: Request, principal: Uploader,
                     engine: EngineDep, settings: SettingsDep) -> Any:
    """Upload a record file with its test condition: validated, features computed, stored in one transaction.

    Multipart form: `file` plus the metadata fields (SI units). 201 with the new run and a `Location`
    header; 200 with the existing run when the same bytes and metadata were uploaded before; 413 over the
    size limit; 415 an unknown file format; 422 invalid content or metadata, with the reason and the field.
    Needs an API key of role uploader or admin.
    """
    upload = await _receive(request, principal, settings)
    try:
        if upload.path is None:
            raise ApiError(422, "missing", "form field 'file' (the record file) is required", field="file")
        if upload.repeated:
            raise ApiError(422, "repeated_field", f"form field {upload.repeated[0]!r} given more than once",
                           field=upload.repeated[0])
        meta = RunMetadata.from_mapping(upload.fields)
        meta = meta.model_copy(update={"gear": await run_in_threadpool(domain.resolve_gear_name, engine, meta.gear)})
        filename = upload.filename or "upload"
        result = await run_in_threadpool(ingest, engine, upload.path, meta, settings=settings, filename=filename)
    except IngestError as exc:
        if exc.field is None and exc.kind != "invalid_metadata":
            exc.field = "file"
        raise
    finally:
        upload.cleanup()
    body = UploadOut.model_validate({**result.summary, "created": result.created}).model_dump(mode="json")
    headers = {"Location": f"{request.scope.get('root_path', '')}/api/v1/runs/{result.run_id}"}
    return JSONResponse(body, status_code=201 if result.created else 200, headers=headers)


# ------------------------------------------------------------------------------------------- inspect


@router.post(
    "/runs/inspect", response_model=InspectOut, summary="List a record file's records (nothing stored)",
    openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["file"], "properties": {
            "file": {"type": "string", "format": "binary", "description": "a record file (UFF 58 / 58b, CSV, TXT)"},
            "z_m": {"type": "number", "exclusiveMinimum": 0, "description": "the lateral spot below the clamp [m], "
                    "to choose the lateral point when the geometry rule applies"}}}}}}},
    responses=error_responses(400, 401, 403, 413, 415, 422, 429),
)
async def inspect_run_file(request: Request, principal: Uploader,
                           settings: SettingsDep) -> Any:
    """The records of a file as the upload would see them: per record its number, scan point, label (UFF ID
    line 1), signal kind, quantity, unit and samples; whether it can be a vibration channel (only response time
    records can), its point's reference record, and, where the file's geometry is in the clamp frame, the role and
    position the geometry rule gives it. Map the channels of `POST /runs` from it (`channels`, by `point` or
    `record`). Nothing is stored. Multipart form: `file`, optional `z_m` [m]. Needs role uploader or admin;
    counts against the upload rate limit."""
    upload = await _receive(request, principal, settings)
    try:
        if upload.path is None:
            raise ApiError(422, "missing", "form field 'file' (the record file) is required", field="file")
        unknown = sorted(set(upload.fields) - {"z_m"})
        if unknown:
            raise ApiError(422, "unknown_field", f"unknown form field {unknown[0]!r}; expected file, z_m",
                           field=unknown[0])
        z_m = None
        if upload.fields.get("z_m", "").strip():
            try:
                z_m = float(upload.fields["z_m"])
            except ValueError:
                z_m = math.nan
            if not (math.isfinite(z_m) and z_m > 0):
                raise ApiError(422, "z_m", f"z_m = {upload.fields['z_m'][:40]!r}: expected a number > 0 [m]",
                               field="z_m")
        return await run_in_threadpool(domain.inspect_file, upload.path, upload.filename or "upload", z_m)
    except IngestError as exc:
        if exc.field is None:
            exc.field = "file"
        raise
    finally:
        upload.cleanup()


# ------------------------------------------------------------------------------------------- reads


_Finite = dict(allow_inf_nan=False)


def _length(suffix: str) -> AliasChoices:
    """``strut_outer_length<suffix>``, also under the deprecated ``strut_length<suffix>``."""
    return AliasChoices(f"strut_outer_length{suffix}", f"strut_length{suffix}")


class RunQuery(BaseModel):
    """The query of ``GET /runs`` [SI units]; bounds are inclusive (deprecated aliases ``strut_length...``): a
    :class:`service.runs.RunFilter` (:meth:`to_filter`) and the answer's ``format`` and table rows ``per``."""

    model_config = ConfigDict(extra="forbid")

    gear: str | None = Field(None, max_length=200, pattern=f"^{gears.NAME_PATTERN}$", description="gear name")
    strut_outer_length: float | None = Field(None, gt=0, validation_alias=_length(""), description="strut outer "
                                             "length L1 [m], within `strut_outer_length_tol`", **_Finite)
    strut_outer_length_tol: float = Field(STRUT_LENGTH_TOL, ge=0, le=10, validation_alias=_length("_tol"),
                                          description="tolerance of `strut_outer_length` [m]", **_Finite)
    strut_outer_length_min: float | None = Field(None, validation_alias=_length("_min"), description="smallest L1 [m]",
                                                 **_Finite)
    strut_outer_length_max: float | None = Field(None, validation_alias=_length("_max"), description="largest L1 [m]",
                                                 **_Finite)
    speed_min: float | None = Field(None, description="smallest speed V [m/s]", **_Finite)
    speed_max: float | None = Field(None, description="largest speed V [m/s]", **_Finite)
    limit: int = Field(100, ge=1, le=1000, description="page size [-]; with `format=csv`/`parquet` every "
                       "matching run unless given")
    offset: int = Field(0, ge=0, le=MAX_ID, description="runs to skip [-]")
    format: Literal["json", "csv", "parquet"] = Field("json", description="`json` (a page), or the table of "
                                                      "`service.tables_export` as `csv` (streamed) or `parquet`")
    per: Literal["run", "channel"] = Field("run", description="table rows (csv, parquet): one per `run` or per "
                                           "`channel`")

    def to_filter(self) -> RunFilter:
        """The run filter of the query (ordered by id)."""
        return RunFilter(**self.model_dump(exclude={"format", "per"}))


@router.get("/runs", response_model=RunPage, summary="List runs (JSON, CSV or Parquet)",
            responses={200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}},
                             "description": "A page of runs as JSON, or every matching run as a table"},
                       **error_responses(401, 403, 422, 429)})
def list_runs(q: Annotated[RunQuery, Query()], _principal: Reader,
              session: SessionDep, engine: EngineDep) -> Any:
    """Runs matching the filters, by id, with the total count. Bounds are inclusive. `format=csv` streams every
    matching run (from `offset`, at most `limit` when given) as one row per run or per channel (`per`), with the
    columns of the client's `.to_frame()` (units in the names: `speed_m_s`)."""
    if q.format == "json":
        return domain.list_runs(session, q.to_filter())
    from service import tables_export as tx

    runs = domain.export_runs(engine, q.to_filter(), limit=q.limit if "limit" in q.model_fields_set else None)
    cols, rows = ((tx.RUN_COLUMNS, tx.run_rows(runs)) if q.per == "run"
                  else (tx.CHANNEL_COLUMNS, tx.channel_rows(runs)))
    return tx.table_response(cols, rows, q.format, "runs" if q.per == "run" else "run-channels")


RunId = Annotated[Id32, Path(description="run id")]
ChannelNumber = Annotated[Id32, Path(description="channel number")]


@router.get("/runs/{run_id}", response_model=RunOut, summary="One run", responses=error_responses(401, 403, 404, 422))
def get_run(run_id: RunId, _principal: Reader,
            session: SessionDep) -> Any:
    """The run: condition, record facts, features and flags."""
    return domain.run_detail(session, run_id)


def _png(png: bytes, filename: str) -> Response:
    return Response(png, media_type="image/png", headers={"Content-Disposition": f'inline; filename="{filename}"'})


def _wants_png(request: Request, format: str | None) -> bool:
    if format is not None:
        return format == "png"
    accept = request.headers.get("accept", "")
    return ("image/png" in accept or "image/*" in accept) and "application/json" not in accept


@router.get(
    "/runs/{run_id}/spectrum", response_model=SpectrumOut, summary="A run's spectrum (JSON or PNG)",
    responses={200: {"content": {"image/png": {}}, "description": "JSON, or a PNG with `format=png` or "
                                                                "`Accept: image/png`"},
               **error_responses(401, 403, 404, 422)},
)
def get_spectrum(*, request: Request, run_id: RunId,
                 format: Literal["json", "png"] | None = Query(None, description="`json` (default) or `png`"),
                 _principal: Reader,
                 session: SessionDep) -> Any:
    """The reduced velocity PSD of the analysis band and the features detected in it; as a PNG the PSD with
    the dominant peak marked and f_d ± u, A_d ± u in the legend."""
    spec = domain.run_spectrum(session, run_id)
    if _wants_png(request, format):
        return _png(spec.png(), f"run-{run_id}-spectrum.png")
    return spec.body()


@router.get(
    "/runs/{run_id}/channels/{number}/spectrum", response_model=ChannelSpectrumOut,
    summary="A channel's spectrum (JSON or PNG), both peaks marked",
    responses={200: {"content": {"image/png": {}}, "description": "JSON, or a PNG with `format=png` or "
                                                                "`Accept: image/png`"},
               **error_responses(401, 403, 404, 422)},
)
def get_channel_spectrum(*, request: Request, run_id: RunId,
                         number: ChannelNumber,
                         format: Literal["json", "png"] | None = Query(None, description="`json` (default) or `png`"),
                         _principal: Reader,
                         session: SessionDep) -> Any:
    """The channel's velocity PSD as recorded, computed from its stored samples by the feature analysis' own
    Welch estimate (``calibration.features.welch_psd``, ``calibration.features.bending.bending_segments``), with its
    stored features and the lines taken out of the record before they were read
    (``features.conditioning.lines``); as a PNG the PSD with the dominant peak f_d, the bending peak f_b and
    the lines taken out marked."""
    spec = domain.channel_spectrum(session, run_id, number)
    if _wants_png(request, format):
        return _png(spec.png(), f"run-{run_id}-channel-{number}-spectrum.png")
    return spec.body()


# ---------------------------------------------------------------------------------------------- exclusion


@router.post("/runs/{run_id}/exclusion", response_model=RunOut, summary="Exclude a run from new calibrations",
             responses=error_responses(401, 403, 404, 409, 422))
async def exclude_run(body: ExclusionIn, run_id: RunId,
                      principal: Uploader,
                      engine: EngineDep) -> Any:
    """Mark the run excluded, with a reason: it is kept and listed (`excluded: true`) but new calibrations
    leave it out; earlier calibrations still name it. Who, when and why are recorded. 409 when it is
    excluded already. Needs role uploader or admin."""
    return await run_in_threadpool(exclude, engine, run_id, body.reason, by=principal.name)


@router.delete("/runs/{run_id}/exclusion", response_model=RunOut, summary="Include an excluded run again",
               responses=error_responses(401, 403, 404, 409, 422))
async def include_run(run_id: RunId, principal: Uploader,
                      engine: EngineDep) -> Any:
    """End the run's exclusion (the event is recorded); new calibrations use it again. 409 when it is not
    excluded. Needs role uploader or admin."""
    return await run_in_threadpool(include, engine, run_id, by=principal.name)
