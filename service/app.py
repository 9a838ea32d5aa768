"""The FastAPI application: ``create_app()`` builds it, ``uvicorn service.app:create_app --factory`` serves it.

Routes live in the modules of :mod:`service.api` named in :data:`ROUTE_MODULES`: each one's ``router`` is
included under ``/api/v1``, and a module's ``root_router`` also at the root (``/health``). OpenAPI is at
``/openapi.json``, the interactive docs at ``/docs`` (Swagger UI) and ``/redoc``, their assets served by the app itself.

The database schema is not created here: ``shimmylab serve`` / ``shimmylab db upgrade`` apply the
migrations before the app starts, tests call :func:`service.migrate.upgrade`.
"""

from __future__ import annotations

import gc
import importlib
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import fastapi_offline
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.staticfiles import StaticFiles
from sqlalchemy import Engine
from starlette.datastructures import Headers
from starlette.responses import HTMLResponse, Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.deps import KeyCache, single_query_values
from service.api.errors import error_response, install_error_handlers, route_table
from service.api.predictions import remembered_answer
from service.auth import api_key_of, has_role, hash_key, verify_key
from service.common import code_version
from service.db import make_engine
from service.prediction_cache import CalibrationStore
from service.ratelimit import TokenBucketLimiter, is_expensive
from service.settings import Settings, get_settings

#: Prefix of every versioned route.
API_PREFIX = "/api/v1"
#: Where the Swagger UI / ReDoc assets are served from (the files ship with the ``fastapi-offline`` package).
DOCS_STATIC = "/docs-static"
DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"
#: Headers set on every response. The CSP allows only this origin; inline scripts and styles
#: are allowed because the Swagger UI and ReDoc pages need them (their JavaScript comes from this origin too),
#: ``blob:`` workers for ReDoc, ``data:`` images for Swagger UI's icons.
SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' "
                               "'unsafe-inline'; img-src 'self' data:; worker-src 'self' blob:; "
                               "frame-ancestors 'none'; base-uri 'self'; form-action 'self'",
}

_SECURITY_RAW = tuple((k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in SECURITY_HEADERS.items())


#: The route modules of :mod:`service.api`, in the order of their paths in the OpenAPI document (a new resource's
#: module is added here; tests/service/api/test_route_modules.py checks that none with a ``router`` is left out).
ROUTE_MODULES = ("calibrations", "gears", "health", "jobs", "limit_cycles", "maps", "predictions", "runs", "samples",
                 "schedules")


def api_modules() -> list[Any]:
    """The modules of :data:`ROUTE_MODULES`, in that order."""
    return [importlib.import_module(f"service.api.{name}") for name in ROUTE_MODULES]


class RateLimitMiddleware:
    """HTTP 429 (JSON body, ``Retry-After``) when a client exceeds ``rate_limit_per_minute``.

    The client is the API key sent (its hash), else the client address. ``/health`` and the docs are not
    limited.
    """

    EXEMPT = ("/health", f"{API_PREFIX}/health", "/docs", "/openapi.json", "/redoc", DOCS_STATIC)

    def __init__(self, app: ASGIApp, limiter: TokenBucketLimiter) -> None:
        self.app = app
        self.limiter = limiter

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.limiter.enabled or scope.get("path", "").startswith(self.EXEMPT):
            await self.app(scope, receive, send)
            return
        wait = self.limiter.acquire(client_id(scope))
        if wait > 0:
            retry = max(1, int(wait + 0.999))
            response = error_response(429, "rate_limited", f"too many requests: over the limit of "
                                      f"{int(round(self.limiter.rate * 60))} per minute; retry in {retry} s",
                                      headers={"Retry-After": str(retry)}, retry_after=retry)
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


class CachedPredictionMiddleware:
    """``GET /api/v1/predictions`` answered from the cache before routing, when the same raw query string has been
    answered before and its answer is still cached (:func:`service.api.predictions.remembered_answer`): the bytes
    the route would send, without its query parsing and dependencies (two thirds of a cached request's time).

    Only for a request the route would let through unchanged: no key and reads open, or a key found in the key
    cache (checked within ``api_key_cache_s``, as the route's authentication reads it); no session cookie (the
    dashboard's requests take the route). Inside the rate limiters and the security headers (added first).
    """

    PATH = f"{API_PREFIX}/predictions"

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    def _answer(self, scope: Scope) -> bytes | None:
        state = scope["app"].state
        store = getattr(state, "calibration_store", None)
        if store is None:
            return None
        headers = Headers(scope=scope)
        if "cookie" in headers:
            return None
        key = api_key_of(headers)
        if key is None:
            if state.settings.read_requires_key:
                return None
        else:
            cache: KeyCache | None = getattr(state, "key_cache", None)
            if cache is None or cache.get(hash_key(key)) is None:
                return None
        return remembered_answer(store, scope.get("query_string", b""))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and scope["path"] == self.PATH:
            body = self._answer(scope)
            if body is not None:
                await send({"type": "http.response.start", "status": 200,
                            "headers": [(b"content-length", str(len(body)).encode()),
                                        (b"content-type", b"application/json")]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


class SecurityHeadersMiddleware:
    """Adds :data:`SECURITY_HEADERS` to every HTTP response (errors, 429s and CORS refusals included)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                raw = list(message.get("headers", ()))
                have = {name.lower() for name, _ in raw}
                raw.extend(h for h in _SECURITY_RAW if h[0] not in have)
                message["headers"] = raw
            await send(message)

        await self.app(scope, receive, send_with_headers)


class JSONCORSMiddleware(CORSMiddleware):
    """Starlette's CORS middleware, but a refused preflight answers the API's JSON error body (400), not text."""

    def preflight_response(self, request_headers: Headers) -> Response:
        """The preflight answer; a refusal (400) as ``{"error": {"code": "cors_refused", ...}}``."""
        response = super().preflight_response(request_headers)
        if response.status_code != 400:
            return response
        reason = bytes(response.body).decode("utf-8", "replace")
        keep = {k: v for k, v in response.headers.items() if k.lower() not in ("content-length", "content-type")}
        return error_response(400, "cors_refused", f"CORS preflight refused: {reason}", field="Origin", headers=keep)


def add_offline_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` whose scripts, styles and favicon the app serves itself from
    :data:`DOCS_STATIC`, so that the docs work on a lab network without internet access."""
    app.mount(DOCS_STATIC, StaticFiles(directory=DOCS_ASSETS), name="docs-static")
    oauth_redirect = "/docs/oauth2-redirect"

    @app.api_route("/docs", methods=["GET", "HEAD"], include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=f"{root}{oauth_redirect}", swagger_js_url=f"{root}{DOCS_STATIC}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_STATIC}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_STATIC}/favicon.png")

    @app.get(oauth_redirect, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.api_route("/redoc", methods=["GET", "HEAD"], include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - ReDoc",
                              redoc_js_url=f"{root}{DOCS_STATIC}/redoc.standalone.js", with_google_fonts=False,
                              redoc_favicon_url=f"{root}{DOCS_STATIC}/favicon.png")


class ExpensiveReadLimitMiddleware:
    """HTTP 429 (JSON, ``Retry-After``) when a client exceeds ``expensive_rate_limit_per_minute`` on the expensive
    reads (:func:`service.ratelimit.is_expensive`: predictions, stability maps, plot PNGs).

    On by default (without it, one anonymous request could hold a core for half a minute). A valid API key of role
    ``rate_limit_exempt_role`` or above lifts it, sent as ``X-API-Key`` or held by a signed-in dashboard session;
    an unknown key counts as none (the route answers 401).
    """

    def __init__(self, app: ASGIApp, limiter: TokenBucketLimiter, exempt_role: str) -> None:
        self.app = app
        self.limiter = limiter
        self.exempt_role = exempt_role

    async def _exempt(self, scope: Scope, key: str) -> bool:
        if self.exempt_role == "none":
            return False
        state = scope["app"].state
        digest = hash_key(key)
        cache: KeyCache | None = getattr(state, "key_cache", None)
        info = cache.get(digest) if cache is not None else None
        if info is None:
            info = await run_in_threadpool(verify_key, state.engine, key)
            if info is not None and cache is not None:
                cache.put(digest, info)
        return info is not None and has_role(info.role, self.exempt_role)

    async def _session_exempt(self, scope: Scope) -> bool:
        from service.web.session import COOKIE, current_session

        if self.exempt_role == "none" or COOKIE not in Request(scope).cookies:
            return False
        web = await run_in_threadpool(current_session, Request(scope))
        return web is not None and has_role(web.key.role, self.exempt_role)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.limiter.enabled:
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        query = scope.get("query_string", b"").decode("latin-1")
        if not is_expensive(scope["method"], scope.get("path", ""), query, headers.get("accept", "")):
            await self.app(scope, receive, send)
            return
        key = api_key_of(headers)
        if (key is not None and await self._exempt(scope, key)) or await self._session_exempt(scope):
            await self.app(scope, receive, send)
            return
        wait = self.limiter.acquire(client_id(scope))
        if wait > 0:
            retry = max(1, int(wait + 0.999))
            lift = ("" if self.exempt_role == "none" else
                    f"; an API key of role {self.exempt_role} or above lifts the limit")
            response = error_response(
                429, "rate_limited", f"too many expensive requests (predictions, stability maps, plots): over "
                f"{int(round(self.limiter.rate * 60))} per minute; retry in {retry} s{lift}",
                headers={"Retry-After": str(retry)}, retry_after=retry)
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


def _needs_only_reader(dependant: Any) -> bool:
    """True when a route's authentication is ``require_role("reader")`` (named ``require_reader``)."""
    stack = list(dependant.dependencies)
    while stack:
        dep = stack.pop()
        if getattr(dep.call, "__name__", "") == "require_reader":
            return True
        stack.extend(dep.dependencies)
    return False


def document_open_reads(app: FastAPI, settings: Settings) -> None:
    """The OpenAPI document says that reads need no key: every operation authenticated as ``reader`` gets the
    empty requirement ``{}`` beside the key schemes in its ``security`` (an optional key: a key that is sent is
    checked), unless the setting ``read_requires_key`` is true."""
    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = FastAPI.openapi(app)
            if not settings.read_requires_key:
                for entry in route_table(app):
                    dependant = getattr(entry.route, "dependant", None)
                    if dependant is None or not _needs_only_reader(dependant):
                        continue
                    for method in entry.methods:
                        op = schema.get("paths", {}).get(entry.path, {}).get(method.lower())
                        if op is not None and {} not in op.setdefault("security", []):
                            op["security"].append({})
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


_frozen = False


def _freeze_start_up_objects() -> None:
    """Once per process, at the first app's start: the objects that exist then (modules, compiled kernels, the
    app: ~300,000) moved out of the garbage collector's reach (:func:`gc.freeze`). A full collection over them took
    160-240 ms, a pause of every request in flight: the cached predictions' p99 (BENCHMARKS.md). The garbage there
    is collected first (once, before any request), or its cycles would never be freed."""
    global _frozen
    if not _frozen:
        _frozen = True
        gc.collect()
        gc.freeze()


def client_id(scope: Scope) -> str:
    """Rate-limit identity of a request: ``key:<sha256 prefix>`` of the API key sent, else ``addr:<host>``."""
    key = api_key_of(Headers(scope=scope))
    if key:
        return "key:" + hash_key(key)[:24]
    client = scope.get("client")
    return f"addr:{client[0] if client else 'unknown'}"


def create_app(settings: Settings | None = None, engine: Engine | None = None) -> FastAPI:
    """Build the shimmylab REST API.

    Parameters
    ----------
    settings : Settings, optional
        Configuration; default :func:`service.settings.get_settings` (the environment).
    engine : Engine, optional
        Database engine (tests); default one made from ``settings.database_url`` at start-up and disposed
        at shutdown. The database must already be migrated.
    """
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        """Build the app's state once: the engine (unless given), the calibration/result caches, the key cache."""
        owned = make_engine(settings=settings) if engine is None else None
        app.state.engine = engine or owned
        app.state.calibration_store = CalibrationStore(app.state.engine, settings)
        app.state.key_cache = KeyCache(settings.api_key_cache_s)
        _freeze_start_up_objects()
        try:
            yield
        finally:
            if owned is not None:
                owned.dispose()

    app = FastAPI(
        title="shimmylab",
        version=code_version(),
        description="Landing-gear shimmy: bench runs and their spectral features, calibrations of the 4-DOF "
                    "nose-gear model, and stability predictions for untested strut heights. SI units "
                    "throughout (m, m/s, N, Hz) unless a field says otherwise. Writes need an API key "
                    "(`X-API-Key: shm_...` or `Authorization: Bearer shm_...`); "
                    + ("reads need one too (setting read_requires_key)." if settings.read_requires_key else
                       "reads need none (a key that is sent is checked, and lifts the limit on expensive reads)."),
        docs_url=None, redoc_url=None, openapi_url="/openapi.json", lifespan=lifespan,
    )
    add_offline_docs(app)
    app.state.settings = settings
    app.state.engine = engine  # a given engine serves without the lifespan too (tests of /health)
    # the limiters are built with the app: the middleware takes its limiter when it is added
    app.state.limiter = TokenBucketLimiter(settings.rate_limit_per_minute)
    app.state.upload_limiter = TokenBucketLimiter(settings.upload_rate_limit_per_minute)
    app.state.gear_limiter = TokenBucketLimiter(settings.gear_rate_limit_per_minute)
    install_error_handlers(app)

    for module in api_modules():
        # a repeated query parameter is refused on every route the same way (422), not only where a router asks
        app.include_router(module.router, prefix=API_PREFIX, dependencies=[Depends(single_query_values)])
        root = getattr(module, "root_router", None)
        if isinstance(root, APIRouter):
            app.include_router(root)

    from service.web import install as install_dashboard

    install_dashboard(app)  # the dashboard's pages at /
    document_open_reads(app, settings)

    app.add_middleware(CachedPredictionMiddleware)  # innermost: inside the limiters and the headers
    app.add_middleware(RateLimitMiddleware, limiter=app.state.limiter)
    app.state.expensive_limiter = TokenBucketLimiter(settings.expensive_rate_limit_per_minute,
                                                     settings.expensive_rate_limit_burst)
    app.add_middleware(ExpensiveReadLimitMiddleware, limiter=app.state.expensive_limiter,
                       exempt_role=settings.rate_limit_exempt_role)
    origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
    if origins:
        app.add_middleware(JSONCORSMiddleware, allow_origins=origins, allow_methods=["*"], allow_headers=["*"],
                           expose_headers=["Location", "Content-Disposition", "Retry-After"])
    app.add_middleware(SecurityHeadersMiddleware)  # outermost: every response, refusals included
    return app
