"""Bench runs: upload (``POST /runs``), list and filter, one run, its spectrum and each channel's (JSON or PNG),
exclusion; the samples downloads are in :mod:`service.api.samples`.

Units: SI throughout (m, m/s, N, Hz, s).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import AliasChoices, BaseModel, ConfigDict, Field
from sqlalchemy import Engine, Select, func, select
from sqlalchemy.orm import Session, selectinload
from starlette.requests import ClientDisconnect

from service import gears, tables
from service.api._multipart import receive_upload
from service.api.deps import (
    Principal,
    get_engine,
    get_session,
    get_settings_dep,
    id_path,
    require_role,
    single_query_values,
)
from service.api.errors import ApiError, error_responses
from service.common import MAX_ID
from service.db import session_scope
from service.ingest import IngestError, InvalidMetadataError, RunMetadata, ingest, run_summary
from service.ingest.queries import current_features
from service.settings import Settings

router = APIRouter(tags=["runs"], dependencies=[Depends(single_query_values)])

#: Largest id accepted in a path [-] (ids are 32-bit integers).
#: Default tolerance of the ``strut_length`` filter [m].
STRUT_LENGTH_TOL = 5e-4


# ------------------------------------------------------------------------------------------- models


class FeaturesOut(BaseModel):
    """Spectral features of a run (BENCH.md section 5), on velocity."""

    algorithm_version: str = Field(description="feature algorithm (`calibration.spectrum.ALGORITHM_VERSION`)")
    frequency_hz: float | None = Field(description="dominant frequency f_d [Hz]")
    frequency_std: float | None = Field(description="standard uncertainty of f_d [Hz]; null for an `edge` record")
    amplitude: float | None = Field(description="band-RMS velocity amplitude A_d [m/s]")
    amplitude_std: float | None = Field(description="standard uncertainty of A_d [m/s]")
    zeta: float | None = Field(description="peak damping feature ζ_d [-]; null when the peak is unresolved")
    zeta_std: float | None = Field(description="standard uncertainty of ζ_d [-]")
    resolved: bool = Field(description="true when the peak is resolved (ζ_d defined)")
    flags: list[str] = Field(description="quality flags of the analysis, e.g. `clipping`, `non_stationary`")
    n_segments: int = Field(description="Welch segments averaged [-]")


class ExclusionOut(BaseModel):
    """Why a run is excluded from new calibrations."""

    at: str = Field(description="when (RFC 3339, UTC)")
    by: str | None = Field(description="the API key's name (or `cli`)")
    reason: str | None = Field(description="why")


class ExclusionIn(BaseModel):
    """The reason for excluding a run."""

    model_config = ConfigDict(extra="forbid")

    reason: str = Field(min_length=1, max_length=2000, pattern=r"\S", description="why the run is excluded, e.g. "
                        "`load mistyped: 1e300 N`")


class BendingOut(BaseModel):
    """Bending-peak features of a lateral channel (BENCH.md section 9.3)."""

    available: bool = Field(description="false: no bending features (`reason` says why, e.g. fs too low)")
    reason: str | None = Field(None, description="why the bending features are unavailable")
    flags: list[str] = Field(default_factory=list, description="`bending_unavailable`, `zeta_at_bound`")
    frequency_hz: float | None = Field(None, description="bending frequency f_b [Hz]")
    frequency_std: float | None = Field(None, description="standard uncertainty of f_b [Hz]")
    amplitude: float | None = Field(None, description="band-RMS velocity amplitude A_b over f_b ± 0.02 f_b [m/s]")
    amplitude_std: float | None = Field(None, description="standard uncertainty of A_b [m/s]")
    zeta: float | None = Field(None, description="bending damping ζ_b [-]")
    zeta_std: float | None = Field(None, description="standard uncertainty of ζ_b [-]")


class LineOut(BaseModel):
    """A deterministic line taken out of a channel's record before its features were read."""

    frequency_hz: float = Field(description="mean frequency of the line [Hz]")
    amplitude: float = Field(description="amplitude of the sinusoid as velocity (peak) [m/s]")
    source: str = Field(description="`rim k=3` (flywheel rim order), `wheel k=1`, `mains k=2` or `detected`")
    ratio: float = Field(description="whole-record periodogram over the continuous spectrum at the line [-]")


class TachoOut(BaseModel):
    """What the channel's once-per-revolution tacho reference record says of the flywheel."""

    revolution_hz: float = Field(description="mean revolution rate of the flywheel [Hz]")
    speed: float | None = Field(None, description="2 π R_fw × revolution rate [m/s] (null without R_fw)")
    wander: float = Field(description="RMS of the per-revolution speed about its mean, relative [-]")
    pulses: int = Field(description="pulses found [-]")


class ConditioningOut(BaseModel):
    """What was taken out of a channel's record before its features were read (``calibration.lines``)."""

    lines: list[LineOut] = Field(default_factory=list, description="lines subtracted: rotation orders, mains, "
                                                                   "detected lines")
    kept_tones: list[float] = Field(default_factory=list, description="unexplained tones kept as the structure's "
                                                                      "own (a limit cycle) and their harmonics [Hz]")
    dropouts: int = Field(0, description="speckle drop-outs found (holds and bursts) [-]")
    dropout_samples: int = Field(0, description="samples replaced by interpolation [-]")
    drift: float = Field(0.0, description="slope of the drift removed [record unit per s] (0: none significant)")
    tacho: TachoOut | None = Field(None, description="the tacho reading, when the channel has a reference record")
    flags: list[str] = Field(default_factory=list, description="`dropouts`, `speed_mismatch` (tacho speed and "
                                                              "stated speed differ by more than 1 %)")


class ChannelFeaturesOut(BaseModel):
    """A channel's features: main (lateral, torsion), bending (lateral), what was taken out of its record
    first, and all flags."""

    main: FeaturesOut | None = Field(None, description="f_d, A_d, ζ_d (BENCH.md 5); null for `other` channels")
    bending: BendingOut | None = Field(None, description="f_b, A_b, ζ_b (BENCH.md 9.3); lateral channels only")
    conditioning: ConditioningOut | None = Field(None, description="lines, drift and drop-outs taken out of the "
                                                 "record before the features were read (null: stored before)")
    flags: list[str] = Field(default_factory=list, description="flags of the channel's features")


class ChannelOut(BaseModel):
    """One channel of a run: which record, which spot, its features."""

    number: int = Field(description="1-based channel number in the run")
    role: str = Field(description="`lateral` (z_m φ′), `torsion` (r θ′) or `other` (stored, not fitted)")
    position: float | None = Field(description="z_m below the clamp (lateral) or r from the steering axis "
                                   "(torsion) [m]")
    primary: bool = Field(description="the run's primary channel (its samples are the run's samples download)")
    record: int = Field(description="1-based record number in the file (dataset 58 or value column)")
    node: int | None = Field(description="UFF response node")
    direction: int | None = Field(description="UFF response direction")
    quantity: str = Field(description="`velocity`, `displacement` or `acceleration`")
    unit: str = Field(description="unit of the stored samples")
    n_samples: int = Field(description="number of samples [-]")
    sha256: str = Field(description="sha256 of the stored samples' bytes [hex]")
    features: ChannelFeaturesOut


class RunOut(BaseModel):
    """A stored run: its test condition, record facts, features and quality flags."""

    run_id: int = Field(description="run id")
    label: str | None = Field(description="short label, e.g. `H1-V05`")
    gear: str | None = Field(description="gear name")
    gear_version: int | None = Field(None, description="the gear file's version the run was measured against")
    strut_outer_length: float = Field(description="strut outer-cylinder free length L1 [m]")
    speed: float = Field(description="flywheel surface speed V [m/s]")
    load: float = Field(description="total vertical load on both wheels F_z [N]")
    p_L: float = Field(description="left tyre pressure / rated pressure [-]")
    p_R: float = Field(description="right tyre pressure / rated pressure [-]")
    z_m: float = Field(description="vibrometer spot distance below the clamp [m]")
    quantity: str = Field(description="`velocity`, `displacement` or `acceleration`")
    unit: str = Field(description="unit of the stored samples, as the file gave it (e.g. `mm/s`)")
    si_scale: float = Field(description="factor from the stored samples to SI (m/s, m or m/s²) [SI unit / unit]")
    sampling_rate: float = Field(description="sampling rate fs [Hz]")
    n_samples: int = Field(description="number of samples [-]")
    duration: float = Field(description="record length [s]")
    start_time: str | None = Field(description="start of the record, ISO 8601 UTC")
    operator: str | None = Field(description="who measured")
    notes: str | None = Field(description="notes")
    source_filename: str = Field(description="uploaded file name")
    source_format: str = Field(description="`uff58`, `uff58b`, `csv` or `txt`")
    source_sha256: str = Field(description="sha256 of the file's bytes [hex]")
    record_number: int = Field(description="1-based record number in the file")
    defaults: list[str] = Field(description="metadata fields taken from the gear file's defaults")
    features: FeaturesOut | None = Field(description="spectral features (current algorithm)")
    flags: list[str] = Field(description="quality flags (of the features and of ingestion)")
    excluded: bool = Field(False, description="true: excluded from new calibrations (kept, and still named by "
                           "the calibrations that used it)")
    exclusion: ExclusionOut | None = Field(None, description="who excluded it, when and why; null when included")
    channels: list[ChannelOut] = Field(default_factory=list, description="the run's channels (the first lateral "
                                       "one is the primary: the fields above describe it)")
    channel_rule: str = Field("single", description="how records were mapped to roles: `single`, `explicit` or "
                              "the geometry rule in words")
    rim_radius: float | None = Field(None, description="flywheel rim radius R_fw [m] (run metadata, else the gear's "
                                     "[bench] rim_radius); null when unknown or stored before it existed")
    mains_frequency: float | None = Field(None, description="mains frequency [Hz] (run metadata, else the gear's "
                                          "[bench], else the setting); null for runs stored before it existed")


class UploadOut(RunOut):
    """The run of an upload: ``created`` false when the same bytes and metadata were stored before."""

    created: bool = Field(description="true: stored by this request (201); false: an existing run (200)")


class RunPage(BaseModel):
    """A page of runs."""

    total: int = Field(description="runs matching the filters [-]")
    limit: int = Field(description="page size [-]")
    offset: int = Field(description="runs skipped [-]")
    items: list[RunOut]


class PsdOut(BaseModel):
    """The reduced velocity PSD of the analysis band."""

    frequency: list[float] = Field(description="frequencies [Hz]")
    psd: list[float] = Field(description="velocity power spectral density [(m/s)²/Hz]")


class SpectrumOut(BaseModel):
    """A run's spectrum: the reduced PSD and the features detected in it."""

    run_id: int
    gear: str | None
    strut_outer_length: float = Field(description="L1 [m]")
    speed: float = Field(description="V [m/s]")
    features: FeaturesOut
    psd: PsdOut


# ------------------------------------------------------------------------------------------- upload

def _upload_schema() -> dict[str, Any]:
    """The multipart request body of ``POST /runs``: the file and the fields of :class:`RunMetadata` (the model
    that validates them), ``gear`` a registered gear's name (:func:`resolve_gear_name`)."""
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


def resolve_gear_name(engine: Engine, name: str) -> str:
    """``name`` if it names a registered gear (or a bundled one, registered on first use:
    :func:`service.gears.resolve_gear`); 422 (``unknown_gear``) for anything else, paths included. The run is
    stored against the gear's latest version."""
    if not gears._NAME.fullmatch(name):
        raise InvalidMetadataError(f"gear {name[:200]!r}: expected a gear name (letters, digits, '_', '.', '-')",
                                   code="unknown_gear", field="gear")
    try:
        gears.resolve_gear(engine, name)
    except gears.GearNotFoundError as exc:
        raise InvalidMetadataError(str(exc), code="unknown_gear", field="gear") from None
    return name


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
    responses={200: {"model": UploadOut, "description": "The same bytes and metadata were uploaded before: "
                                                         "the existing run"},
               201: {"description": "Stored: the new run (Location header)"},
               **error_responses(400, 401, 403, 413, 415, 422, 429)},
)
async def upload_run(request: Request, principal: Principal = Depends(require_role("uploader")),
                     engine: Engine = Depends(get_engine), settings: Settings = Depends(get_settings_dep)) -> Any:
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
        meta = meta.model_copy(update={"gear": await run_in_threadpool(resolve_gear_name, engine, meta.gear)})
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


class RecordListingOut(BaseModel):
    """One record of a file, as listed for mapping (header only)."""

    record: int = Field(description="1-based record number (dataset 58, in file order)")
    point: int = Field(description="scan point number (UFF response node)")
    direction: int = Field(description="UFF response direction")
    direction_label: str = Field(description="`+Y`, `-Z`, ...")
    label: str = Field(description="the record's label (UFF ID line 1), e.g. `Vib  Velocity`")
    kind: Literal["response", "reference", "spectrum", "frf", "coherence", "other"] = Field(
        description="signal kind: `response` (a vibrometer time record: the only kind a vibration channel can be), "
                    "`reference` (a reference time record: tacho or force), `spectrum`, `frf`, `coherence`, `other`")
    kind_name: str = Field(description="the kind in words")
    function_type: int = Field(description="UFF function type (1 = time response, 2 = auto spectrum, ...)")
    function_name: str = Field(description="the function type in words")
    quantity: str = Field(description="the ordinate's quantity, e.g. `velocity`, `voltage`")
    unit: str = Field(description="the ordinate's unit label")
    n_samples: int = Field(description="number of values [-]")
    step: float = Field(description="abscissa increment [s for a time record, Hz for a spectrum]")
    step_unit: str = Field(description="`s` or `Hz`")
    vibration: bool = Field(description="true: can be mapped to a vibration role (a response time record)")
    reference_record: int | None = Field(description="the reference time record at the same point, if any (carried "
                                         "with the channel)")
    role: Literal["lateral", "torsion", "other"] | None = Field(
        description="the role the clamp-frame geometry rule gives it; null where the rule does not apply")
    position: float | None = Field(description="its position by the geometry rule [m]: z_m below the clamp "
                                   "(lateral) or r from the steering axis (torsion); null where the rule does not "
                                   "apply")
    coordinates: list[float] | None = Field(description="the point's (x, y, z) in the file's geometry [m], if any")


class InspectOut(BaseModel):
    """A file's records, for choosing the channel mapping of an upload (nothing is stored)."""

    filename: str = Field(description="the uploaded file's name")
    format: Literal["uff", "text"] = Field(description="`uff` or `text` (a text file's records are its value "
                                           "columns: not listed)")
    n_records: int = Field(description="records (datasets 58) in the file [-]")
    records: list[RecordListingOut]
    points: list[int] = Field(description="scan points with a vibrometer (response) time record")
    geometry: Literal["none", "clamp", "scanning_head"] = Field(
        description="the file's geometry (dataset 15/2411): `clamp` (the geometry rule applies: roles and positions "
                    "pre-filled), `scanning_head` (a 2-D scanning-head frame: give the mapping), or `none`")
    rule: str | None = Field(description="the geometry rule in words, when it applies")


def _inspect(path: Any, filename: str, z_m: float | None) -> dict[str, Any]:
    from service.ingest.channels import GEOMETRY_RULE, geometry_mapping, read_geometry_info, reference_record_number
    from service.ingest.record import detect_format
    from service.ingest.uff import list_records

    if detect_format(path) != "uff":
        return {"filename": filename, "format": "text", "n_records": 0, "records": [], "points": [],
                "geometry": "none", "rule": None}
    infos = list_records(path)
    geometry = read_geometry_info(path)
    frame = "none" if not geometry.points else ("scanning_head" if geometry.head_frame else "clamp")
    responses = [i for i in infos if i.kind == "response"]
    suggested: dict[int, Any] = {}
    if frame == "clamp" and responses:
        specs = geometry_mapping([i.node for i in responses], geometry.points, z_m if z_m is not None else 0.0,
                                 [i.number for i in responses])
        suggested = {s.record: s for s in specs or ()}
    records = []
    for i in infos:
        spec = suggested.get(i.number)
        xyz = geometry.points.get(i.node)
        records.append({**i.to_dict(), "vibration": i.kind == "response",
                        "reference_record": reference_record_number(infos, i.number) if i.kind == "response" else None,
                        "role": spec.role if spec else None, "position": spec.position if spec else None,
                        "coordinates": list(xyz) if xyz is not None else None})
    return {"filename": filename, "format": "uff", "n_records": len(infos), "records": records,
            "points": sorted({i.node for i in responses}), "geometry": frame,
            "rule": GEOMETRY_RULE if suggested else None}


@router.post(
    "/runs/inspect", response_model=InspectOut, summary="List a record file's records (nothing stored)",
    openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "required": ["file"], "properties": {
            "file": {"type": "string", "format": "binary", "description": "a record file (UFF 58 / 58b, CSV, TXT)"},
            "z_m": {"type": "number", "exclusiveMinimum": 0, "description": "the lateral spot below the clamp [m], "
                    "to choose the lateral point when the geometry rule applies"}}}}}}},
    responses=error_responses(400, 401, 403, 413, 415, 422, 429),
)
async def inspect_run_file(request: Request, principal: Principal = Depends(require_role("uploader")),
                           settings: Settings = Depends(get_settings_dep)) -> Any:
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
        return await run_in_threadpool(_inspect, upload.path, upload.filename or "upload", z_m)
    except IngestError as exc:
        if exc.field is None:
            exc.field = "file"
        raise
    finally:
        upload.cleanup()


# ------------------------------------------------------------------------------------------- reads


def _run_query() -> Select[tuple[tables.Run]]:
    return select(tables.Run).options(selectinload(tables.Run.features), selectinload(tables.Run.gear),
                                      selectinload(tables.Run.channels))


def _get_run(session: Session, run_id: int) -> tables.Run:
    run = session.scalars(_run_query().where(tables.Run.id == run_id)).one_or_none()
    if run is None:
        raise ApiError(404, "not_found", f"run {run_id} not found", field="run_id")
    return run


_Finite = dict(allow_inf_nan=False)


def _length(suffix: str) -> AliasChoices:
    """``strut_outer_length<suffix>``, also under the deprecated ``strut_length<suffix>``."""
    return AliasChoices(f"strut_outer_length{suffix}", f"strut_length{suffix}")


class RunFilter(BaseModel):
    """The query of ``GET /runs`` [SI units]; bounds are inclusive (deprecated aliases ``strut_length...``)."""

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


@router.get("/runs", response_model=RunPage, summary="List runs (JSON, CSV or Parquet)",
            responses={200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}},
                             "description": "A page of runs as JSON, or every matching run as a table"},
                       **error_responses(401, 403, 422, 429)})
def list_runs(q: Annotated[RunFilter, Query()], _principal: Principal = Depends(require_role("reader")),
              session: Session = Depends(get_session), engine: Engine = Depends(get_engine)) -> Any:
    """Runs matching the filters, by id, with the total count. Bounds are inclusive. `format=csv` streams every
    matching run (from `offset`, at most `limit` when given) as one row per run or per channel (`per`), with the
    columns of the client's `.to_frame()` (units in the names: `speed_m_s`)."""
    conds = _run_conditions(q)
    if q.format != "json":
        from service import tables_export as tx

        limit = q.limit if "limit" in q.model_fields_set else None
        runs = _export_runs(engine, conds, q.offset, limit)
        cols, rows = ((tx.RUN_COLUMNS, tx.run_rows(runs)) if q.per == "run"
                      else (tx.CHANNEL_COLUMNS, tx.channel_rows(runs)))
        return tx.table_response(cols, rows, q.format, "runs" if q.per == "run" else "run-channels")
    R = tables.Run
    total = session.scalar(select(func.count()).select_from(R).where(*conds)) or 0
    runs = session.scalars(_run_query().where(*conds).order_by(R.id).limit(q.limit).offset(q.offset)).all()
    return {"total": total, "limit": q.limit, "offset": q.offset, "items": [run_summary(r) for r in runs]}


def _run_conditions(q: RunFilter) -> list[Any]:
    """The WHERE conditions of the filters of ``q``."""
    length, tol = q.strut_outer_length, q.strut_outer_length_tol
    R = tables.Run
    conds = []
    if q.gear is not None:
        conds.append(R.gear_id.in_(select(tables.Gear.id).where(tables.Gear.name == q.gear)))
    if length is not None:
        conds += [R.strut_outer_length >= length - tol, R.strut_outer_length <= length + tol]
    for col, lo, hi in ((R.strut_outer_length, q.strut_outer_length_min, q.strut_outer_length_max),
                        (R.speed, q.speed_min, q.speed_max)):
        if lo is not None:
            conds.append(col >= lo)
        if hi is not None:
            conds.append(col <= hi)
    return conds


def _export_runs(engine: Engine, conds: list[Any], offset: int, limit: int | None,
                 chunk: int = 100) -> Iterator[dict[str, Any]]:
    """The summaries of the matching runs by id, read ``chunk`` runs per query (keyset on the id, a session per
    chunk, samples and PSD bytes not loaded): a streamed export holds one chunk, whatever the row count."""
    from sqlalchemy.orm import defer

    R = tables.Run
    query = select(R).options(selectinload(R.features).defer(tables.Features.psd_freq)
                              .defer(tables.Features.psd), selectinload(R.gear),
                              selectinload(R.channels).options(defer(tables.RunChannel.data)))
    last, left, skip = None, limit, offset
    while left is None or left > 0:
        n = chunk if left is None else min(chunk, left)
        with session_scope(engine) as session:
            page = query.where(*conds, *(() if last is None else (R.id > last,))).order_by(R.id).limit(n)
            runs = session.scalars(page.offset(skip) if skip else page).all()
            summaries = [run_summary(r) for r in runs]
        skip = 0
        if not summaries:
            return
        yield from summaries
        last = summaries[-1]["run_id"]
        if left is not None:
            left -= len(summaries)
        if len(summaries) < n:
            return


RunId = id_path("run id")
ChannelNumber = id_path("channel number")


def run_channel(run: tables.Run, number: int) -> tables.RunChannel:
    """The run's channel ``number``; 404 (field ``number``) naming how many channels the run has."""
    ch = next((c for c in run.channels if c.number == number), None)
    if ch is None:
        raise ApiError(404, "not_found", f"run {run.id} has no channel {number} (it has {len(run.channels)})",
                       field="number")
    return ch


@router.get("/runs/{run_id}", response_model=RunOut, summary="One run", responses=error_responses(401, 403, 404, 422))
def get_run(run_id: int = RunId, _principal: Principal = Depends(require_role("reader")),
            session: Session = Depends(get_session)) -> Any:
    """The run: condition, record facts, features and flags."""
    return run_summary(_get_run(session, run_id))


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
def get_spectrum(request: Request, run_id: int = RunId,
                 format: Literal["json", "png"] | None = Query(None, description="`json` (default) or `png`"),
                 _principal: Principal = Depends(require_role("reader")),
                 session: Session = Depends(get_session)) -> Any:
    """The reduced velocity PSD of the analysis band and the features detected in it; as a PNG the PSD with
    the dominant peak marked and f_d ± u, A_d ± u in the legend."""
    run = _get_run(session, run_id)
    feats = current_features(run)
    if feats is None:
        raise ApiError(404, "not_found", f"run {run_id} has no features", field="run_id")
    freq, psd = feats.psd_arrays()
    summary = feats.summary()
    if _wants_png(request, format):
        from service.plots.spectrum import spectrum_png

        name = run.gear.name if run.gear else ""
        condition = (f"$L_1$ = {run.strut_outer_length:g} m, $V$ = {run.speed:g} m/s, $F_z$ = {run.load:g} N, "
                     f"$p_L$/$p_R$ = {run.p_L:g}/{run.p_R:g}, {run.quantity} record at {run.sampling_rate:g} Hz, "
                     f"{run.duration:.4g} s")
        png = spectrum_png(freq, psd, frequency_hz=summary["frequency_hz"], frequency_std=summary["frequency_std"],
                           amplitude=summary["amplitude"], amplitude_std=summary["amplitude_std"],
                           zeta=summary["zeta"], zeta_std=summary["zeta_std"], flags=summary["flags"], gear=name,
                           run=f"run {run.id}" + (f" ({run.label})" if run.label else ""), condition=condition)
        return Response(png, media_type="image/png",
                        headers={"Content-Disposition": f'inline; filename="run-{run.id}-spectrum.png"'})
    return {"run_id": run.id, "gear": run.gear.name if run.gear else None,
            "strut_outer_length": run.strut_outer_length, "speed": run.speed, "features": summary,
            "psd": {"frequency": [float(x) for x in freq], "psd": [float(x) for x in psd]}}


class ChannelSpectrumOut(BaseModel):
    """A channel's spectrum: the Welch PSD of the main band (0.1-60 Hz) and, for a lateral channel with a
    bending peak, of the bending band (95-525 Hz), with the stored features."""

    run_id: int
    channel: ChannelOut
    psd: PsdOut = Field(description="main band 0.1-60 Hz")
    bending_psd: PsdOut | None = Field(description="bending band 95-525 Hz (lateral channels with fs > 1050 Hz)")


@router.get(
    "/runs/{run_id}/channels/{number}/spectrum", response_model=ChannelSpectrumOut,
    summary="A channel's spectrum (JSON or PNG), both peaks marked",
    responses={200: {"content": {"image/png": {}}, "description": "JSON, or a PNG with `format=png` or "
                                                                "`Accept: image/png`"},
               **error_responses(401, 403, 404, 422)},
)
def get_channel_spectrum(request: Request, run_id: int = RunId,
                         number: int = ChannelNumber,
                         format: Literal["json", "png"] | None = Query(None, description="`json` (default) or `png`"),
                         _principal: Principal = Depends(require_role("reader")),
                         session: Session = Depends(get_session)) -> Any:
    """The channel's velocity PSD as recorded, computed from its stored samples by the feature analysis' own
    Welch estimate (``calibration.spectrum.welch_psd``, ``calibration.bending.bending_segments``), with its
    stored features and the lines taken out of the record before they were read
    (``features.conditioning.lines``); as a PNG the PSD with the dominant peak f_d, the bending peak f_b and
    the lines taken out marked."""
    from calibration.features import bending, welch_psd

    run = _get_run(session, run_id)
    ch = run_channel(run, number)
    x = np.asarray(ch.array(), dtype=np.float64) * ch.si_scale
    fs = run.sampling_rate
    f_main, p_main = welch_psd(x, fs, ch.quantity)
    bend = (ch.features or {}).get("bending") or None
    bending_psd = None
    if bend and bend.get("available"):
        f_b, segs = bending.bending_segments(x, fs, ch.quantity)
        bending_psd = {"frequency": [float(v) for v in f_b], "psd": [float(v) for v in segs.mean(axis=0)]}
    summary = ch.summary()
    if _wants_png(request, format):
        from service.plots.spectrum import spectrum_png

        main = summary["features"].get("main") or {}
        freq = np.concatenate([f_main, np.asarray(bending_psd["frequency"])]) if bending_psd else f_main
        psd = np.concatenate([p_main, np.asarray(bending_psd["psd"])]) if bending_psd else p_main
        pos = "" if ch.position is None else f" at {ch.position:g} m"
        png = spectrum_png(freq, psd, frequency_hz=main.get("frequency_hz"), frequency_std=main.get("frequency_std"),
                           amplitude=main.get("amplitude"), amplitude_std=main.get("amplitude_std"),
                           zeta=main.get("zeta"), zeta_std=main.get("zeta_std"),
                           flags=summary["features"].get("flags", []), gear=run.gear.name if run.gear else "",
                           run=f"run {run.id}" + (f" ({run.label})" if run.label else "")
                           + f", channel {ch.number}: {ch.role}{pos}",
                           condition=f"$L_1$ = {run.strut_outer_length:g} m, $V$ = {run.speed:g} m/s, "
                                     f"record {ch.record_number}, {ch.quantity} at {fs:g} Hz",
                           bending=bend,
                           lines=(summary["features"].get("conditioning") or {}).get("lines") or [])
        return Response(png, media_type="image/png", headers={
            "Content-Disposition": f'inline; filename="run-{run.id}-channel-{ch.number}-spectrum.png"'})
    return {"run_id": run.id, "channel": summary,
            "psd": {"frequency": [float(v) for v in f_main], "psd": [float(v) for v in p_main]},
            "bending_psd": bending_psd}


# ---------------------------------------------------------------------------------------------- exclusion


def _exclusion_call(fn: Any, *args: Any, **kw: Any) -> Any:
    from service.exclusions import ExclusionError

    try:
        return fn(*args, **kw)
    except ExclusionError as exc:
        raise ApiError(404 if exc.code == "not_found" else 409, exc.code, str(exc), field="run_id") from None


@router.post("/runs/{run_id}/exclusion", response_model=RunOut, summary="Exclude a run from new calibrations",
             responses=error_responses(401, 403, 404, 409, 422))
async def exclude_run(body: ExclusionIn, run_id: int = RunId,
                      principal: Principal = Depends(require_role("uploader")),
                      engine: Engine = Depends(get_engine)) -> Any:
    """Mark the run excluded, with a reason: it is kept and listed (`excluded: true`) but new calibrations
    leave it out; earlier calibrations still name it. Who, when and why are recorded. 409 when it is
    excluded already. Needs role uploader or admin."""
    from service.exclusions import exclude_run as exclude

    return await run_in_threadpool(_exclusion_call, exclude, engine, run_id, body.reason, by=principal.name)


@router.delete("/runs/{run_id}/exclusion", response_model=RunOut, summary="Include an excluded run again",
               responses=error_responses(401, 403, 404, 409, 422))
async def include_run(run_id: int = RunId, principal: Principal = Depends(require_role("uploader")),
                      engine: Engine = Depends(get_engine)) -> Any:
    """End the run's exclusion (the event is recorded); new calibrations use it again. 409 when it is not
    excluded. Needs role uploader or admin."""
    from service.exclusions import include_run as include

    return await run_in_threadpool(_exclusion_call, include, engine, run_id, by=principal.name)
