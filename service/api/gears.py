"""Gears: register a gear file (``POST /gears``), list them, show one with its versions, envelope and derived
quantities, delete an unused version.

A gear file is the TOML of ``data/gears/paper-nlg.toml`` (SI units). ``POST /gears`` takes it as the raw body
(``Content-Type: application/toml`` or ``text/plain``) or as the multipart file field ``file``, by role
**uploader** or above:

- 201 and ``Location: /api/v1/gears/{name}/versions/{version}``: stored as a new version (1 for a new name,
  N+1 for new content under an existing name);
- 200: the same content was registered before, the existing version;
- 422 ``invalid_gear`` (not TOML, a missing or unknown key, a value out of range or in the wrong unit, over
  the size limit ``SHIMMYLAB_MAX_GEAR_BYTES``): ``field`` names the key, the message the expected unit;
  nothing is stored;
- 409 ``gear_conflict``: the same content is registered under another name.

The name is the file's ``[gear] name``; for a file without one, the ``name`` query parameter or the multipart
file name's stem. ``DELETE /gears/{name}/versions/{version}`` (role admin) answers 409 ``gear_in_use`` when runs
or calibrations use the version.

The registry's errors (:mod:`service.gears`: ``gear_not_found``, ``gear_in_use``, ``gear_conflict``,
``invalid_gear``, ``too_large``, ``gear_busy``) are :mod:`service.errors` errors: the app's error handler gives
them their status (:data:`service.api.errors.ERROR_STATUS`), their ``field`` and ``key`` and, for ``gear_busy``,
``Retry-After``.
"""

from __future__ import annotations

import math
from pathlib import PurePath
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.requests import ClientDisconnect

from service import gears
from service.api._multipart import FORM_OVERHEAD, receive_upload
from service.api.deps import Admin, EngineDep, Id32, Principal, Reader, SessionDep, SettingsDep, Uploader, offset_query
from service.api.errors import ApiError, error_responses, stored_responses
from service.api.types import CountsFirst, Page
from service.db import session_scope
from service.settings import Settings

router = APIRouter(tags=["gears"])

#: Content types of a raw gear-file body.
TOML_TYPES = ("application/toml", "text/plain", "text/toml", "application/x-toml")

GearName = Annotated[str, Path(pattern=f"^{gears.NAME_PATTERN}$", max_length=200,
                               description="gear name, e.g. `bench-uav`")]
GearVersion = Annotated[Id32, Path(description="version of the gear name (1, 2, ...)")]


# ------------------------------------------------------------------------------------------- models


class GearVersionOut(BaseModel):
    """One stored version of a gear name."""

    version: int = Field(description="version number (1, 2, ... per name)")
    sha256: str = Field(description="sha256 of the file's exact text [hex]")
    source: str | None = Field(description="who registered it: `bundled`, `cli`, `api:key <id>`, ...")
    created_at: str | None = Field(description="when it was stored, ISO 8601 UTC")
    runs: int = Field(description="runs measured against this version [-]")
    calibrations: int = Field(description="calibrations made with this version [-]")


class RangeOut(BaseModel):
    """The valid range of one condition quantity (a lower bound of 0 excludes 0)."""

    lo: float = Field(description="lower bound [unit]")
    hi: float = Field(description="upper bound [unit]")
    unit: str = Field(description="unit of the bounds (`-`: ratio to the rated tyre pressure)")
    declared: bool = Field(description="true: the gear file's `[envelope]` declares it; false: a derived default")
    rule: str = Field(description="where the range comes from (the gear file, or the default rule)")


class EnvelopeOut(BaseModel):
    """The envelope: the conditions the gear description is valid for."""

    strut_outer_length: RangeOut = Field(description="strut outer-cylinder length L1 [m]")
    speed: RangeOut = Field(description="rolling speed V [m/s]")
    load: RangeOut = Field(description="total vertical load on the gear F_z [N]")
    pressure: RangeOut = Field(description="tyre pressure / rated pressure p_L, p_R [-]")


class StrutPointOut(BaseModel):
    """Strut quantities at one outer-cylinder length (Eqs. 19-20, BENCH.md section 1.2)."""

    strut_outer_length: float = Field(description="L1 [m]")
    K_phi: float = Field(description="lateral bending stiffness K_φ, Eq. (19) [N/m, used as N m/rad]")
    K_theta: float = Field(description="torsional stiffness K_θ, Eq. (20) [N m/rad]")
    H: float = Field(description="attachment-to-contact height H(L1) [m]")
    I_phi: float = Field(description="lateral-bending inertia I_φ(L1) [kg m²]")
    nominal: bool = Field(description="true at the gear's nominal L1")


class ConditionOut(BaseModel):
    """The gear's default condition (its nominal values)."""

    strut_outer_length: float = Field(description="L1 [m]")
    speed: float = Field(description="V [m/s]")
    load: float = Field(description="F_z [N]")
    p_L: float = Field(description="left tyre pressure / rated [-]")
    p_R: float = Field(description="right tyre pressure / rated [-]")


class ModeOut(BaseModel):
    """One shimmy mode (an oscillatory eigenvalue pair)."""

    eigenvalue: list[float] = Field(description="[Re, Im] of the eigenvalue [1/s]")
    frequency_hz: float = Field(description="damped frequency [Hz]")
    damping_ratio: float = Field(description="damping ratio [-] (negative: unstable)")
    torsional_fraction: float = Field(description="torsional share of the kinetic energy [-]")
    label: str = Field(description="`torsional` or `lateral`")


class ModesOut(BaseModel):
    """Eigenvalues and shimmy modes of the linearisation at straight rolling (MODEL.md section 7)."""

    stable: bool = Field(description="every eigenvalue has a negative real part")
    eigenvalues: list[list[float]] = Field(description="all eigenvalues as [Re, Im] [1/s]")
    modes: list[ModeOut]


class DerivedOut(BaseModel):
    """Quantities derived from the gear file."""

    strut: list[StrutPointOut] = Field(description="K_φ, K_θ, H, I_φ over the envelope's L1 range and at the "
                                                   "nominal L1")
    nominal_condition: ConditionOut
    variant: str = Field(description="model variant of the nominal modes (the gear's default)")
    nominal_modes: ModesOut = Field(description="modes at the nominal condition, from the gear file's own "
                                                "coefficients (no calibration)")


class GearOut(BaseModel):
    """A gear version: its content, every version of its name, its envelope and derived quantities."""

    name: str = Field(description="gear name")
    version: int = Field(description="the version shown")
    latest_version: int = Field(description="the newest version of the name")
    sha256: str = Field(description="sha256 of the content [hex]")
    description: str = Field(description="the file's `[gear] description`")
    variant: str = Field(description="default model variant")
    source: str | None = Field(description="who registered this version")
    created_at: str | None = Field(description="when this version was stored, ISO 8601 UTC")
    content: str = Field(description="the TOML file, exactly as registered")
    versions: list[GearVersionOut] = Field(description="every version of the name, oldest first")
    envelope: EnvelopeOut
    derived: DerivedOut


class GearRegisteredOut(GearOut):
    """The gear version of a registration."""

    created: bool = Field(description="true: stored now as a new version (201); false: the same content was "
                                      "registered before (200)")


class GearSummaryOut(BaseModel):
    """A registered gear name and its latest version."""

    name: str
    latest_version: int = Field(description="the newest version")
    n_versions: int = Field(description="versions stored [-]")
    sha256: str = Field(description="sha256 of the latest version's content [hex]")
    description: str = Field(description="`[gear] description` of the latest version")
    created_at: str | None = Field(description="when the latest version was stored, ISO 8601 UTC")


class GearList(Page[GearSummaryOut], CountsFirst):
    """A page of the registered gear names, by name."""

    total: int = Field(description="gear names registered [-]")
    offset: int = Field(description="gear names skipped [-]")


# ------------------------------------------------------------------------------------------- helpers


def limit_gear_writes(request: Request, principal: Principal, settings: Settings) -> None:
    """429 ``rate_limited`` (with ``Retry-After``) when the key is over ``gear_rate_limit_per_minute`` gear writes."""
    limiter = getattr(request.app.state, "gear_limiter", None)
    wait = limiter.acquire(f"key:{principal.key_id}") if limiter is not None else 0.0
    if wait > 0:
        retry = max(1, math.ceil(wait))
        raise ApiError(429, "rate_limited", f"too many gear writes: over {settings.gear_rate_limit_per_minute} per "
                       f"minute for this API key (setting gear_rate_limit_per_minute); retry in {retry} s",
                       headers={"Retry-After": str(retry)}, extra={"retry_after": retry})


async def _read_raw(request: Request, limit: int) -> bytes:
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise gears.GearTooLargeError(f"the gear file is {int(length):,} bytes; the limit is {limit:,} bytes (setting "
                                      "SHIMMYLAB_MAX_GEAR_BYTES; a commented gear file is about 5 kB)", key="file")
    body = bytearray()
    try:
        async for chunk in request.stream():
            body.extend(chunk)
            if len(body) > limit:
                raise gears.GearTooLargeError(f"the gear file is over the limit of {limit:,} bytes (setting "
                                              "SHIMMYLAB_MAX_GEAR_BYTES; a commented gear file is about 5 kB)",
                                              key="file")
    except ClientDisconnect:
        raise ApiError(400, "client_disconnected", "the client went away during the upload") from None
    return bytes(body)


async def _read_multipart(request: Request, limit: int,
                          settings: Settings) -> tuple[bytes, str | None, str | None]:
    """(file bytes, the form field ``name`` or None, the file name's stem or None)."""
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit + FORM_OVERHEAD:
        raise gears.GearTooLargeError(f"the request is {int(length):,} bytes; the limit of a gear file is {limit:,} "
                                      "bytes (setting SHIMMYLAB_MAX_GEAR_BYTES)", key="file")
    try:
        upload = await receive_upload(request, file_field="file", max_file_bytes=limit,
                                      chunk_bytes=settings.upload_chunk_bytes, tmp_dir=settings.upload_tmp_dir)
    except ClientDisconnect:
        raise ApiError(400, "client_disconnected", "the client went away during the upload") from None
    except ApiError as exc:
        if exc.status == 413:
            raise gears.GearTooLargeError(f"the gear file is over the limit of {limit:,} bytes (setting "
                                          "SHIMMYLAB_MAX_GEAR_BYTES)", key="file") from None
        raise
    try:
        if upload.path is None:
            raise ApiError(422, "missing", "multipart field 'file' (the gear's TOML file) is required", field="file")
        unknown = sorted(set(upload.fields) - {"name"})
        if unknown:
            raise ApiError(422, "unknown_field", f"unknown form field {unknown[0][:60]!r}; expected file and "
                           "optionally name", field=unknown[0][:60])
        if upload.repeated:
            raise ApiError(422, "repeated_field", f"form field {upload.repeated[0]!r} given more than once",
                           field=upload.repeated[0])
        data = upload.path.read_bytes()
        stem = PurePath(upload.filename).stem if upload.filename else None
        return data, upload.fields.get("name") or None, stem
    finally:
        upload.cleanup()


def _toml_body_schema() -> dict[str, Any]:
    text = {"schema": {"type": "string", "description": "the gear file (TOML, SI units; see "
                                                        "`shimmylab gears new --from bench-uav`)"}}
    return {"requestBody": {"required": True, "content": {
        "application/toml": text, "text/plain": text,
        "multipart/form-data": {"schema": {"type": "object", "required": ["file"], "properties": {
            "file": {"type": "string", "format": "binary", "description": "the gear file (TOML)"},
            "name": {"type": "string", "description": "the name, for a file without `[gear] name`"}}}}}}}


# ------------------------------------------------------------------------------------------- routes


@router.post(
    "/gears", response_model=GearRegisteredOut, status_code=201, summary="Register a gear file",
    openapi_extra=_toml_body_schema(),
    responses={**stored_responses(GearRegisteredOut, "The same content was registered before: the existing version",
                                  "Stored as a new version (Location header)", 400, 401, 403, 415, 422, 429),
               409: {"model": error_responses(409)[409]["model"],
                     "description": "The same content is registered under another name"}},
)
async def register_gear(
    request: Request,
    principal: Uploader,
    engine: EngineDep,
    settings: SettingsDep,
    name: str | None = Query(None, pattern=f"^{gears.NAME_PATTERN}$", max_length=200,
                             description="the gear's name, for a file without `[gear] name`"),
) -> Any:
    """Validate and store a gear file (raw TOML body or multipart `file`): 201 new version, 200 the same
    content as an existing version, 422 naming the key at fault (nothing stored), 429 over the key's
    `gear_rate_limit_per_minute`. Role uploader or above."""
    limit_gear_writes(request, principal, settings)
    limit = settings.max_gear_bytes
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    default_name = None
    if ctype == "multipart/form-data":
        data, form_name, default_name = await _read_multipart(request, limit, settings)
        if form_name is not None:
            if name is not None and form_name != name:
                raise ApiError(422, "invalid_request", f"name given twice, as {name!r} (query) and {form_name!r} "
                               "(form field)", field="name")
            name = gears.check_name(form_name)
    elif ctype in TOML_TYPES:
        data = await _read_raw(request, limit)
    else:
        raise ApiError(415, "unsupported_media_type", f"expected the gear file as a {', '.join(TOML_TYPES)} body or "
                       f"as the multipart field 'file', got {ctype or 'no Content-Type'}", field="Content-Type")

    source = f"api:key {principal.key_id}" if principal.key_id is not None else "api"

    def store() -> tuple[dict[str, Any], JSONResponse]:
        with session_scope(engine, write=True) as session:
            row, created = gears.register(session, data, source=source, name=name, default_name=default_name,
                                          max_bytes=limit)
            session.flush()
            body = {**gears.show(session, row.name, row.version), "created": created}
            out = GearRegisteredOut.model_validate(body).model_dump(mode="json")
            # rendered inside the transaction: an answer that cannot be sent stores nothing
            return out, JSONResponse(out, status_code=201 if created else 200)

    out, response = await run_in_threadpool(store)
    response.headers["Location"] = (f"{request.scope.get('root_path', '')}/api/v1/gears/{out['name']}/versions/"
                                    f"{out['version']}")
    return response


@router.get("/gears", response_model=GearList, summary="List the registered gears",
            responses=error_responses(401, 403, 422, 429))
def list_gears(_principal: Reader, session: SessionDep,
               limit: int = Query(100, ge=1, le=1000, description="page size [-]"),
               offset: int = offset_query("gear names to skip [-]")) -> Any:
    """The registered gear names with their latest version, by name, a page at a time (`limit`, `offset`), with
    the total count. The summaries hold no derived quantity (`GET /gears/{name}` has them)."""
    items = [g.as_dict() for g in gears.list_gears(session, limit=limit, offset=offset)]
    return {"total": gears.count_gears(session), "limit": limit, "offset": offset, "items": items}


@router.get("/gears/{name}", response_model=GearOut, summary="A gear: its latest version, every version",
            responses=error_responses(401, 403, 404, 422, 429))
def get_gear(name: GearName, _principal: Reader, session: SessionDep) -> Any:
    """The latest version's content, envelope and derived quantities (K_φ and K_θ over the envelope's L1 range,
    the nominal modes at the gear's default condition), and the list of versions."""
    return gears.show(session, name)


@router.get("/gears/{name}/versions/{version}", response_model=GearOut, summary="One version of a gear",
            responses=error_responses(401, 403, 404, 422, 429))
def get_gear_version(name: GearName, version: GearVersion, _principal: Reader, session: SessionDep) -> Any:
    """Exactly this version: its content, envelope and derived quantities."""
    return gears.show(session, name, version)


@router.delete("/gears/{name}/versions/{version}", status_code=204, summary="Delete an unused gear version",
               responses={409: {"model": error_responses(409)[409]["model"],
                                "description": "Runs or calibrations use the version"},
                          **error_responses(401, 403, 404, 422, 429)})
def delete_gear_version(request: Request, name: GearName, version: GearVersion, principal: Admin, engine: EngineDep,
                        settings: SettingsDep) -> Response:
    """Delete a version no run and no calibration uses (409 `gear_in_use`, naming them, otherwise); counts
    against the key's `gear_rate_limit_per_minute`. Role admin."""
    limit_gear_writes(request, principal, settings)
    with session_scope(engine, write=True) as session:
        gears.delete(session, name, version)
    return Response(status_code=204)
