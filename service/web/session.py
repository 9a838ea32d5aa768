"""Dashboard sessions: sign in with an API key, get a signed ``HttpOnly; SameSite=Strict`` cookie.

The cookie holds ``<key id>.<expiry [unix s]>.<nonce>.<HMAC-SHA256 signature>``; nothing secret is in it and
the plain API key is never stored. On every request the key id is looked up again (cached a few seconds), so
a revoked key ends its sessions too. Sign-out revokes the session on the server: its nonce goes to the table
``revoked_sessions`` until the cookie's expiry, and a cookie whose nonce is there is refused (at once in the
process that signed out, within :data:`REVOCATION_CACHE_S` in the others, and after restarts).
The CSRF token is bound to the session: ``HMAC(secret, "csrf:" + nonce)``.
Forms carry it as the hidden field ``csrf_token``, the JavaScript layer as the header ``X-CSRF-Token``; a
state-changing request with the cookie but without the matching token answers 403.

Settings (environment, prefix ``SHIMMYLAB_``): ``session_ttl_s`` (session lifetime [s], default 8 h),
``session_secret`` (signing secret; default a random one per process, so a restart signs everyone out: set it
when uvicorn runs several worker processes).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime

import cachetools
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy import Engine, delete
from starlette.requests import HTTPConnection

from service.auth import KeyInfo, _info
from service.common import utcnow
from service.db import session_scope
from service.tables import ApiKey, RevokedSession

#: Name of the session cookie.
COOKIE = "shimmylab_session"
#: Header the JavaScript layer sends the CSRF token in.
CSRF_HEADER = "x-csrf-token"
#: Form field of the CSRF token.
CSRF_FIELD = "csrf_token"
#: How long a process trusts that a session is not revoked before it looks again [s].
REVOCATION_CACHE_S = 5.0
#: Methods that change nothing (no CSRF token needed).
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class WebSettings(BaseSettings):
    """Settings of the dashboard's sessions.

    Attributes
    ----------
    session_ttl_s : int
        Lifetime of a session from sign-in [s]. Default 28 800 (a working day); then the user signs in again.
    session_secret : str
        Secret the cookies are signed with; empty (default): a random secret made when the process starts.
    session_cookie_secure : bool
        Set the cookie's ``Secure`` attribute (serve over HTTPS). Default false (a lab PC on plain HTTP).
    """

    model_config = SettingsConfigDict(env_prefix="SHIMMYLAB_", extra="ignore")

    session_ttl_s: int = 28_800
    session_secret: str = ""
    session_cookie_secure: bool = False


@dataclass(frozen=True)
class WebSession:
    """A valid session: the key it was opened with and its CSRF token."""

    key: KeyInfo
    csrf: str
    expires: int
    nonce: str = ""


class SessionSigner:
    """Makes and checks session cookies and their CSRF tokens (HMAC-SHA256 with one secret)."""

    def __init__(self, settings: WebSettings | None = None) -> None:
        self.settings = settings or WebSettings()
        secret = self.settings.session_secret or secrets.token_hex(32)
        self._secret = secret.encode("utf-8")
        self._keys: cachetools.TTLCache[int, KeyInfo | None] = cachetools.TTLCache(10_000, 5.0)
        self._live: cachetools.TTLCache[str, bool] = cachetools.TTLCache(10_000, REVOCATION_CACHE_S)
        self._revoked: cachetools.TTLCache[str, bool] = cachetools.TTLCache(10_000, self.settings.session_ttl_s)
        self._lock = threading.Lock()

    def _mac(self, message: str) -> str:
        return hmac.new(self._secret, message.encode("utf-8"), hashlib.sha256).hexdigest()

    def csrf_of(self, nonce: str) -> str:
        """The CSRF token of the session with ``nonce``."""
        return self._mac("csrf:" + nonce)[:40]

    def make(self, key: KeyInfo, now: float | None = None) -> str:
        """A new cookie value for ``key``, valid ``session_ttl_s`` from ``now`` [unix s]."""
        expires = int((now or time.time()) + self.settings.session_ttl_s)
        body = f"{key.id}.{expires}.{secrets.token_hex(16)}"
        return f"{body}.{self._mac(body)}"

    def _key(self, engine: Engine, key_id: int) -> KeyInfo | None:
        with self._lock:
            if key_id in self._keys:
                return self._keys[key_id]
        with session_scope(engine) as s:
            row = s.get(ApiKey, key_id)
            info = _info(row) if row is not None and row.revoked_at is None else None
        with self._lock:
            self._keys[key_id] = info
        return info

    def _is_revoked(self, engine: Engine, nonce: str) -> bool:
        with self._lock:
            if nonce in self._revoked:
                return True
            if nonce in self._live:
                return False
        with session_scope(engine) as s:
            revoked = s.get(RevokedSession, nonce) is not None
        with self._lock:
            (self._revoked if revoked else self._live)[nonce] = True
        return revoked

    def revoke(self, engine: Engine, session: WebSession) -> None:
        """End ``session`` on the server: its nonce is refused from now on, by every process sharing the
        database, until the cookie's expiry; rows of sessions that have expired are pruned."""
        expires = datetime.fromtimestamp(session.expires, UTC)
        with session_scope(engine, write=True) as s:
            s.execute(delete(RevokedSession).where(RevokedSession.expires_at < utcnow()))
            if s.get(RevokedSession, session.nonce) is None:
                s.add(RevokedSession(nonce=session.nonce, key_id=session.key.id, expires_at=expires))
        with self._lock:
            self._live.pop(session.nonce, None)
            self._revoked[session.nonce] = True

    def forget(self, key_id: int) -> None:
        """Drop a cached key (after a revocation through this process)."""
        with self._lock:
            self._keys.pop(key_id, None)

    def check(self, engine: Engine, value: str | None, now: float | None = None) -> WebSession | None:
        """The session of a cookie value: None when missing, forged, expired or its key revoked."""
        if not value or len(value) > 300:
            return None
        parts = value.split(".")
        if len(parts) != 4 or not parts[0].isdigit() or not parts[1].isdigit():
            return None
        body = ".".join(parts[:3])
        if not hmac.compare_digest(self._mac(body), parts[3]):
            return None
        expires = int(parts[1])
        if expires < (now or time.time()):
            return None
        info = self._key(engine, int(parts[0]))
        if info is None or self._is_revoked(engine, parts[2]):
            return None
        return WebSession(key=info, csrf=self.csrf_of(parts[2]), expires=expires, nonce=parts[2])


def signer_of(conn: HTTPConnection) -> SessionSigner:
    """The app's signer (made on first use and kept in ``app.state.session_signer``)."""
    state = conn.app.state
    signer = getattr(state, "session_signer", None)
    if signer is None:
        signer = state.session_signer = SessionSigner()
    return signer


def current_session(conn: HTTPConnection) -> WebSession | None:
    """The request's valid dashboard session, or None (remembered on ``request.state``)."""
    if hasattr(conn.state, "web_session"):
        return conn.state.web_session
    found = signer_of(conn).check(conn.app.state.engine, conn.cookies.get(COOKIE))
    conn.state.web_session = found
    return found


def csrf_ok(session: WebSession, token: str | None) -> bool:
    """True when ``token`` is the session's CSRF token (constant-time comparison)."""
    return bool(token) and hmac.compare_digest(session.csrf, token)


async def session_key_info(request: HTTPConnection, method: str) -> KeyInfo | None:
    """The API's alternative to ``X-API-Key``: the key of a valid dashboard session, or None without one.

    A state-changing ``method`` needs the session's CSRF token in ``X-CSRF-Token`` (a
    :class:`~service.errors.ForbiddenError` ``csrf_failed`` otherwise: 403), so that another site cannot make a
    signed-in browser write.
    """
    from fastapi.concurrency import run_in_threadpool

    from service.errors import ForbiddenError

    if COOKIE not in request.cookies:
        return None
    web = await run_in_threadpool(current_session, request)
    if web is None:
        return None
    if method.upper() not in SAFE_METHODS and not csrf_ok(web, request.headers.get(CSRF_HEADER)):
        raise ForbiddenError("a request with the dashboard's session cookie must carry its CSRF token in the "
                             "X-CSRF-Token header", code="csrf_failed", field="X-CSRF-Token")
    return web.key
