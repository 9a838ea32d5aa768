"""Dependencies shared by the routers: settings, engine, sessions, API-key authentication, and their ``Annotated``
aliases.

    from service.api.deps import Id32, SessionDep, Uploader

    @router.post("/things/{thing_id}", status_code=201)
    def create_thing(thing_id: Id32, principal: Uploader, session: SessionDep) -> ...: ...

The aliases: :data:`SessionDep` (a read session), :data:`EngineDep`, :data:`SettingsDep`; :data:`Reader`,
:data:`Uploader`, :data:`Admin` (the caller's :class:`Principal`, of at least that role); :data:`Id32` (a path
id 1..:data:`service.common.MAX_ID`; add a description with ``Annotated[Id32, Path(description=...)]``).

Authentication: the key comes in the header ``X-API-Key: shm_...`` or ``Authorization: Bearer shm_...``.
``require_role(role)`` answers 401 without a key or with an unknown or revoked one, 403 when the key's
role is below ``role`` (reader < uploader < admin). ``require_role("reader")`` lets requests without a
key through (as :data:`ANONYMOUS`) unless the setting ``read_requires_key`` is true; a key that is given
is always checked.
"""

from __future__ import annotations

import threading
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import Annotated, Any

import cachetools
from fastapi import Depends, Path, Query, Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from service.api.errors import ApiError
from service.auth import KeyInfo, api_key_of, has_role, hash_key, role_rank, verify_key
from service.common import MAX_ID
from service.settings import Settings

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="ApiKey",
                              description="API key `shm_...` (`shimmylab keys create --role ...`)")
bearer_scheme = HTTPBearer(auto_error=False, scheme_name="Bearer",
                           description="API key `shm_...` as a bearer token")


@dataclass(frozen=True)
class Principal:
    """Who is calling.

    Attributes
    ----------
    key_id : int | None
        The API key's id; None for an anonymous reader (open reads).
    name : str
        The key's name (``anonymous`` without a key).
    role : str
        ``reader``, ``uploader`` or ``admin``.
    """

    key_id: int | None
    name: str
    role: str

    @property
    def anonymous(self) -> bool:
        """True when no key was given (open reads)."""
        return self.key_id is None


#: The principal of a keyless read when reads are open.
ANONYMOUS = Principal(key_id=None, name="anonymous", role="reader")


def get_settings_dep(request: Request) -> Settings:
    """The app's :class:`Settings` (``app.state.settings``)."""
    return request.app.state.settings


def get_engine(request: Request) -> Engine:
    """The app's engine (``app.state.engine``, given to :func:`service.app.create_app` or made in its lifespan)."""
    return request.app.state.engine


def get_session(engine: Engine = Depends(get_engine)) -> Iterator[Session]:
    """A read session for one request (closed afterwards; writers use :func:`service.db.session_scope`)."""
    with Session(engine, expire_on_commit=False) as session:
        yield session


def no_nul_query(request: Request) -> None:
    """Refuse a query parameter holding a NUL character (422 naming it): no name, number or date holds one, and
    PostgreSQL cannot compare a text with one (it answered a filter such as ``gear=a%00b`` with an error)."""
    for name, value in request.query_params.multi_items():
        if "\x00" in name or "\x00" in value:
            raise ApiError(422, "invalid_request", f"query parameter {name[:60]!r} holds a NUL character",
                           field=name.replace("\x00", "")[:60] or "query")


async def single_query_values(request: Request) -> None:
    """Refuse a query parameter given more than once (422): every parameter of this API is a single value; and
    one holding a NUL character (:func:`no_nul_query`).

    ``async`` (it reads only the parsed query): FastAPI runs a plain ``def`` dependency on the thread pool, a
    thread hop that cost each request of these routers about as much as the whole cached prediction."""
    no_nul_query(request)
    seen: set[str] = set()
    for name, _ in request.query_params.multi_items():
        if name in seen:
            raise ApiError(422, "invalid_request", f"query parameter {name!r} given more than once; expected one value",
                           field=name)
        seen.add(name)


class KeyCache:
    """Checked keys remembered for ``ttl`` seconds (a :class:`cachetools.TTLCache`; only valid keys)."""

    def __init__(self, ttl: float) -> None:
        self._items: cachetools.TTLCache[str, KeyInfo] | None = cachetools.TTLCache(10_000, ttl) if ttl > 0 else None
        self._lock = threading.Lock()

    def get(self, digest: str) -> KeyInfo | None:
        """The cached key of this sha256, or None."""
        if self._items is None:
            return None
        with self._lock:
            return self._items.get(digest)

    def put(self, digest: str, info: KeyInfo) -> None:
        """Remember a valid key."""
        if self._items is not None:
            with self._lock:
                self._items[digest] = info


def _unauthorized(message: str, code: str = "unauthorized") -> ApiError:
    return ApiError(401, code, message, field="X-API-Key", headers={"WWW-Authenticate": 'Bearer realm="shimmylab"'})


async def authenticate(request: Request) -> KeyInfo | None:
    """The valid key of the request; None when no key is given. 401 for an unknown or revoked key."""
    key = api_key_of(request.headers)
    if key is None:  # the dashboard's session cookie (+ CSRF header for writes) stands in for a key
        from service.web.session import session_key_info

        return await session_key_info(request, request.method)
    digest = hash_key(key)
    cache: KeyCache = request.app.state.key_cache
    info = cache.get(digest)
    if info is None:
        engine = get_engine(request)
        info = await run_in_threadpool(verify_key, engine, key)
        if info is None:
            raise _unauthorized("the API key is unknown or revoked; create one with "
                                "`shimmylab keys create --role ...`", code="invalid_api_key")
        cache.put(digest, info)
    return info


def require_role(role: str) -> Callable[..., Awaitable[Principal]]:
    """Dependency factory: the caller must hold a key of at least ``role`` (reads may be open).

    Returns a dependency that yields the :class:`Principal` (also stored as ``request.state.principal``).
    401 without a key, or with an unknown or revoked key; 403 when the role is too low.
    """
    role_rank(role)

    async def dependency(request: Request,
                         _x_api_key: str | None = Security(api_key_header),
                         _bearer: HTTPAuthorizationCredentials | None = Security(bearer_scheme)) -> Principal:
        info = await authenticate(request)
        if info is None:
            settings: Settings = request.app.state.settings
            if role == "reader" and not settings.read_requires_key:
                request.state.principal = ANONYMOUS
                return ANONYMOUS
            what = "reading" if role == "reader" else f"this request (role {role} or above)"
            raise _unauthorized(f"an API key is needed for {what}: send it as `X-API-Key: shm_...` or "
                                "`Authorization: Bearer shm_...`")
        if not has_role(info.role, role):
            raise ApiError(403, "forbidden", f"the API key {info.prefix}... (id {info.id}) has role {info.role}; "
                           f"this request needs role {role} or above")
        principal = Principal(key_id=info.id, name=info.name, role=info.role)
        request.state.principal = principal
        return principal

    dependency.__name__ = f"require_{role}"
    return dependency


#: A read session for one request (:func:`get_session`).
SessionDep = Annotated[Session, Depends(get_session)]
#: The app's engine (:func:`get_engine`).
EngineDep = Annotated[Engine, Depends(get_engine)]
#: The app's settings (:func:`get_settings_dep`).
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
#: The caller, with a key of role reader or above (or anonymous when reads are open).
Reader = Annotated[Principal, Depends(require_role("reader"))]
#: The caller, with a key of role uploader or above.
Uploader = Annotated[Principal, Depends(require_role("uploader"))]
#: The caller, with a key of role admin.
Admin = Annotated[Principal, Depends(require_role("admin"))]
#: A path parameter holding an id, version or number: an integer 1..:data:`service.common.MAX_ID` (422 beyond,
#: before any query).
Id32 = Annotated[int, Path(ge=1, le=MAX_ID)]


def id_query(description: str) -> Any:
    """An optional query parameter holding an id or version: 1..:data:`service.common.MAX_ID`, default None."""
    return Query(None, ge=1, le=MAX_ID, description=description)


def offset_query(description: str) -> Any:
    """The ``offset`` query parameter of a list: 0..:data:`service.common.MAX_ID`, default 0."""
    return Query(0, ge=0, le=MAX_ID, description=description)
