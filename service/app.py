"""The FastAPI application: ``create_app()`` builds it, ``uvicorn service.app:create_app --factory`` serves it.

Routes live in the modules of :mod:`service.api`; every module there that defines a module-level
``router`` is included under ``/api/v1`` (found with :mod:`pkgutil`, so a new resource needs no edit
here), and a module's ``root_router`` also at the root (``/health``). OpenAPI is at ``/openapi.json``,
the interactive docs at ``/docs``.

The database schema is not created here: ``shimmylab serve`` / ``shimmylab db upgrade`` apply the
migrations before the app starts, tests call :func:`service.migrate.upgrade`.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from sqlalchemy import Engine
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

import service.api
from service.api._cache import CalibrationStore
from service.api.deps import KeyCache
from service.api.errors import error_response, install_error_handlers
from service.auth import api_key_of, hash_key
from service.common import code_version
from service.db import make_engine
from service.ratelimit import TokenBucketLimiter
from service.settings import Settings, get_settings

#: Prefix of every versioned route.
API_PREFIX = "/api/v1"


def api_modules() -> list[Any]:
    """The modules of :mod:`service.api` that define a ``router``, by name."""
    found = []
    for info in sorted(pkgutil.iter_modules(service.api.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{service.api.__name__}.{info.name}")
        if isinstance(getattr(module, "router", None), APIRouter):
            found.append(module)
    return found


class RateLimitMiddleware:
    """HTTP 429 (JSON body, ``Retry-After``) when a client exceeds ``rate_limit_per_minute``.

    The client is the API key sent (its hash), else the client address. ``/health`` and the docs are not
    limited.
    """

    EXEMPT = ("/health", f"{API_PREFIX}/health", "/docs", "/openapi.json", "/redoc")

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
                    "(`X-API-Key: shm_...` or `Authorization: Bearer shm_...`).",
        docs_url="/docs", redoc_url=None, openapi_url="/openapi.json", lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.engine = engine  # a given engine serves without the lifespan too (tests of /health)
    # the limiters are built with the app: the middleware takes its limiter when it is added
    app.state.limiter = TokenBucketLimiter(settings.rate_limit_per_minute)
    app.state.upload_limiter = TokenBucketLimiter(settings.upload_rate_limit_per_minute)
    install_error_handlers(app)

    for module in api_modules():
        app.include_router(module.router, prefix=API_PREFIX)
        root = getattr(module, "root_router", None)
        if isinstance(root, APIRouter):
            app.include_router(root)

    from service.web import install as install_dashboard

    install_dashboard(app)  # the dashboard's pages at /

    app.add_middleware(RateLimitMiddleware, limiter=app.state.limiter)
    origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
    if origins:
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["*"], allow_headers=["*"],
                           expose_headers=["Location", "Content-Disposition", "Retry-After"])
    return app
