"""JSON error bodies for every error response of the REST API.

Every 4xx (and the rare 5xx) answers with one shape::

    {"error": {"code": "invalid_metadata", "message": "speed = -1 m/s: expected > 0", "field": "speed"}}

``code`` is stable (clients and tests switch on it), ``message`` says what was wrong and what is expected,
``field`` names the request field at fault (or null). Some errors add keys: ``kind`` for ingestion errors,
``errors`` (every failed check) for request validation, ``retry_after`` [s] for 429.

Raise :class:`ApiError` from a route for a specific error; :func:`install_error_handlers` maps it, the
errors of the lower layers (:class:`calibration.errors.ShimmyError`, ingestion errors included, by the
table :data:`ERROR_STATUS`), FastAPI's request validation (422) and Starlette's HTTP exceptions (404, 405,
...) to that shape. Anything else is a programming error: 500 ``internal_error``, logged.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import iter_route_contexts
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path

from calibration.errors import ConditionError, GearFileError, ShimmyError
from service.errors import (
    BusyError,
    ConflictError,
    ForbiddenError,
    NotAcceptableError,
    NotFoundError,
    ServiceError,
    TooManyError,
)
from service.ingest.errors import FileTooLargeError, IngestError, UnsupportedFormatError

log = logging.getLogger("shimmylab.api")

#: Default ``code`` of an HTTP status.
STATUS_CODES: dict[int, str] = {
    400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed",
    406: "not_acceptable", 409: "conflict", 411: "length_required", 413: "too_large", 415: "unsupported_format",
    422: "invalid_request", 429: "rate_limited", 500: "internal_error", 503: "unavailable",
}

#: HTTP status and ``code`` of the errors of the lower layers (a bad input, worded for the user): the first
#: row whose type the error is an instance of wins, so subclasses come first. An error with a ``code``
#: attribute of its own (ingestion errors, :class:`calibration.features.SpectrumError`) answers with it;
#: ingestion errors add their ``kind`` and ``field``.
ERROR_STATUS: tuple[tuple[type[ShimmyError], int, str], ...] = (
    (NotFoundError, 404, "not_found"),
    (ForbiddenError, 403, "forbidden"),
    (ConflictError, 409, "conflict"),
    (NotAcceptableError, 406, "not_acceptable"),
    (TooManyError, 429, "rate_limited"),
    (BusyError, 503, "unavailable"),
    (ServiceError, 422, "invalid_request"),
    (FileTooLargeError, 413, "too_large"),
    (UnsupportedFormatError, 415, "unsupported_format"),
    (IngestError, 422, "invalid_content"),
    (ConditionError, 422, "invalid_condition"),
    (GearFileError, 422, "invalid_gear"),
    (ShimmyError, 422, "invalid_input"),
)


def error_status(exc: ShimmyError) -> tuple[int, str]:
    """(HTTP status, error ``code``) of a lower-layer error, from :data:`ERROR_STATUS`."""
    status, code = next((s, c) for t, s, c in ERROR_STATUS if isinstance(exc, t))
    own = getattr(exc, "code", None)
    return status, own if isinstance(own, str) and own else code


class ErrorDetail(BaseModel):
    """What went wrong."""

    model_config = ConfigDict(extra="allow")

    code: str = Field(description="stable machine-readable error code, e.g. `not_found`, `invalid_metadata`")
    message: str = Field(description="what was wrong and what is expected")
    field: str | None = Field(None, description="the request field at fault, if any")


class ErrorResponse(BaseModel):
    """Body of every error response."""

    error: ErrorDetail


class ApiError(Exception):
    """An error response: raise it from a route or a dependency.

    Parameters
    ----------
    status : int
        HTTP status.
    code : str
        Stable error code (see :data:`STATUS_CODES` for the defaults).
    message : str
        What was wrong and what is expected.
    field : str, optional
        The request field at fault.
    headers : mapping, optional
        Extra response headers (``WWW-Authenticate``, ``Retry-After``).
    extra : mapping, optional
        More keys of the ``error`` object.
    """

    def __init__(self, status: int, code: str, message: str, *, field: str | None = None,
                 headers: Mapping[str, str] | None = None, extra: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.headers = dict(headers or {})
        self.extra = dict(extra or {})


def error_body(code: str, message: str, field: str | None = None, **extra: Any) -> dict[str, Any]:
    """The JSON error body ``{"error": {...}}``."""
    return {"error": {"code": code, "message": message, "field": field, **extra}}


def error_response(status: int, code: str, message: str, field: str | None = None, *,
                   headers: Mapping[str, str] | None = None, **extra: Any) -> JSONResponse:
    """A :class:`JSONResponse` with the error body."""
    return JSONResponse(error_body(code, message, field, **extra), status_code=status, headers=dict(headers or {}))


_DESCRIPTIONS = {
    400: "Malformed request", 401: "No API key, or an unknown or revoked one", 403: "The API key's role is too low",
    404: "Not found", 406: "The requested representation is not available", 413: "Upload over the size limit",
    415: "Unknown file format", 422: "Invalid request, content or metadata (the field is named)",
    429: "Too many requests (see Retry-After)", 503: "Unavailable",
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries with the error body for these statuses."""
    return {s: {"model": ErrorResponse, "description": _DESCRIPTIONS.get(s, "Error")} for s in statuses}


def stored_responses(model: type, existing: str, created: str, *statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` of an idempotent create: 200 with ``model`` when the same content was stored before
    (``existing`` describes it), 201 when it is stored now (``created``), and the error bodies of ``statuses``."""
    return {200: {"model": model, "description": existing}, 201: {"description": created},
            **error_responses(*statuses)}


def _loc_field(loc: Iterable[Any]) -> str | None:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header", "cookie", "form"):
        parts = parts[1:]
    return ".".join(parts) or None


def validation_error_body(errors: list[Mapping[str, Any]]) -> dict[str, Any]:
    """Error body of a request-validation failure: the first failed field in ``field``, all in ``errors``."""
    items = []
    for e in errors:
        loc = list(e.get("loc", ()))
        # a body that is no JSON (loc: body, character position) or not an object (loc: body) is the body's fault
        whole_body = bool(loc) and loc[0] == "body" and (e.get("type") == "json_invalid" or len(loc) == 1)
        items.append({"field": "body" if whole_body else _loc_field(loc), "location": str(loc[0]) if loc else None,
                      "message": str(e.get("msg", "invalid")), "type": str(e.get("type", ""))})
    first = items[0] if items else {"field": None, "message": "invalid request"}
    where = f"{first['field']}: " if first.get("field") else ""
    return error_body("invalid_request", f"{where}{first['message']}", first.get("field"), errors=items)


async def _api_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    return error_response(exc.status, exc.code, exc.message, exc.field, headers=exc.headers, **exc.extra)


async def _shimmy_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ShimmyError)
    status, code = error_status(exc)
    if isinstance(exc, IngestError):
        return error_response(status, code, str(exc), exc.field, kind=exc.kind)
    if isinstance(exc, ServiceError):
        retry = exc.retry_after_s
        extra = {**exc.extra, **({"retry_after": retry} if retry is not None else {})}
        headers = {"Retry-After": str(retry)} if retry is not None else None
        return error_response(status, code, str(exc), exc.field, headers=headers, **extra)
    return error_response(status, code, str(exc), getattr(exc, "field", None))


def _literal_methods(request: Request) -> set[str]:
    """The methods of the routes whose literal path (no template) the request's path is."""
    path = request.scope.get("path", "")
    return {m for e in route_table(request.app) if "{" not in e.path and e.regex.match(path) for m in e.methods}


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    literal = _literal_methods(request)
    if literal and request.method not in literal:
        # e.g. GET /runs/inspect: a path of its own (POST only), read by the template /runs/{run_id} as an id
        allow = ", ".join(sorted(literal))
        return error_response(405, "method_not_allowed", f"method {request.method} is not allowed on this path; "
                              f"allowed: {allow}", headers={"Allow": allow})
    return JSONResponse(validation_error_body(list(exc.errors())), status_code=422)


@dataclass(frozen=True)
class RouteEntry:
    """One route of the app: its path template, the regex of that template, its methods, the route."""

    path: str
    regex: re.Pattern[str]
    methods: frozenset[str]
    route: Any


def route_table(app: Any) -> list[RouteEntry]:
    """Every route of ``app`` with a path and methods, routers included (computed once per app)."""
    table = getattr(app.state, "route_table", None)
    if table is None:
        table = []
        for rc in iter_route_contexts(app.routes):
            methods = getattr(rc, "methods", None)
            path = getattr(rc, "path_format", None) or getattr(rc, "path", None)
            if methods and path:
                table.append(RouteEntry(path, compile_path(path)[0], frozenset(methods), rc.route))
        app.state.route_table = table
    return table


def allowed_methods(request: Request) -> list[str]:
    """The methods the app answers at the request's path, as the OpenAPI document lists them: those of the
    routes whose literal path it is, else of every route whose template matches. A path can have several
    routes (``GET`` and ``POST /predictions``), and Starlette's 405 named only the first one's methods."""
    path = request.scope.get("path", "")
    matching = [e for e in route_table(request.app) if e.regex.match(path)]
    literal = [e for e in matching if "{" not in e.path]
    return sorted({m for e in (literal or matching) for m in e.methods})


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail
    if exc.status_code == 405:
        methods = allowed_methods(request)
        allow = ", ".join(methods) or (exc.headers or {}).get("Allow", "")
        return error_response(405, "method_not_allowed", f"method {request.method} is not allowed on this path; "
                              f"allowed: {allow or 'none'}", headers={**(exc.headers or {}), "Allow": allow})
    if isinstance(detail, Mapping) and "code" in detail:
        return error_response(exc.status_code, str(detail["code"]), str(detail.get("message", "")),
                              detail.get("field"), headers=exc.headers)
    if exc.status_code == 400 and detail == "There was an error parsing the body":
        # FastAPI's answer to a JSON body that is not UTF-8 text: the documented 422 of a body that is no JSON
        return error_response(422, "invalid_request", "body: not a JSON document (expected UTF-8 JSON text)", "body")
    code = STATUS_CODES.get(exc.status_code, "error" if exc.status_code < 500 else "internal_error")
    return error_response(exc.status_code, code, str(detail), headers=exc.headers)


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return error_response(500, "internal_error", "internal server error (logged); please report it")


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the JSON body of this module."""
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(ShimmyError, _shimmy_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
