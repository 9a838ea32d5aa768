"""API keys: random ``shm_<random>`` secrets of which only the sha256 and a short prefix are stored.

Roles are ordered ``reader`` < ``uploader`` < ``admin``: a key of a role may do everything the roles
below it may. The plain key is shown once, when it is created; it cannot be recovered from the database.

    >>> from service.auth import create_key, verify_key            # doctest: +SKIP
    >>> created = create_key(engine, role="uploader", name="bench PC")
    >>> created.key                                                # 'shm_...' (print it once)
    >>> verify_key(engine, created.key).role                        # 'uploader'
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import Engine, select

from service.db import session_scope
from service.tables import ApiKey, utcnow

#: Roles in increasing order of rights.
ROLES: tuple[str, ...] = ("reader", "uploader", "admin")
#: Every key starts with this.
KEY_PREFIX = "shm_"
#: Characters of the key (after ``shm_``) kept in the ``prefix`` column to tell keys apart.
SHOWN_CHARS = 8


def role_rank(role: str) -> int:
    """Position of ``role`` in :data:`ROLES` (0 = reader); ValueError for an unknown role."""
    try:
        return ROLES.index(role)
    except ValueError:
        raise ValueError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}") from None


def has_role(actual: str, required: str) -> bool:
    """True when a key of role ``actual`` may do what ``required`` may."""
    return role_rank(actual) >= role_rank(required)


def hash_key(key: str) -> str:
    """sha256 of the key's UTF-8 bytes [hex]."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def api_key_of(headers: Mapping[str, str]) -> str | None:
    """The API key a request presents (``X-API-Key: shm_...`` or ``Authorization: Bearer shm_...``), or None.

    The one reader of the key: authentication and the rate limiter's client identity both use it. ``headers``
    is case-insensitive (Starlette's ``Headers``).
    """
    key = (headers.get("x-api-key") or "").strip()
    if key:
        return key
    scheme, _, credentials = (headers.get("authorization") or "").partition(" ")
    return credentials.strip() or None if scheme.lower() == "bearer" else None


def generate_key() -> str:
    """A new random key: ``shm_`` and 43 URL-safe characters (256 bits)."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


@dataclass(frozen=True)
class KeyInfo:
    """A stored key, without its secret.

    Attributes
    ----------
    id : int
        Key id (``shimmylab keys revoke ID``).
    name : str
        Who or what uses it.
    role : str
        ``reader``, ``uploader`` or ``admin``.
    prefix : str
        The first characters of the key (``shm_`` and 8 more), to recognise it.
    created_at, revoked_at : datetime
        When it was made and revoked (None while valid), UTC.
    """

    id: int
    name: str
    role: str
    prefix: str
    created_at: datetime
    revoked_at: datetime | None

    @property
    def active(self) -> bool:
        """True while not revoked."""
        return self.revoked_at is None

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (ISO 8601 times)."""
        return {"id": self.id, "name": self.name, "role": self.role, "prefix": self.prefix,
                "created_at": self.created_at.isoformat() if self.created_at else None,
                "revoked_at": self.revoked_at.isoformat() if self.revoked_at else None, "active": self.active}


@dataclass(frozen=True)
class CreatedKey:
    """A key just created: its stored description and the plain key (shown once)."""

    info: KeyInfo
    key: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form, with the plain key."""
        return {**self.info.to_dict(), "key": self.key}


def _utc(t: datetime | None) -> datetime | None:
    """SQLite returns naive datetimes: they are UTC."""
    return t.replace(tzinfo=UTC) if t is not None and t.tzinfo is None else t


def _info(row: ApiKey) -> KeyInfo:
    return KeyInfo(id=row.id, name=row.name, role=row.role, prefix=row.prefix, created_at=_utc(row.created_at),
                   revoked_at=_utc(row.revoked_at))


def create_key(engine: Engine, *, role: str, name: str | None = None) -> CreatedKey:
    """Make a new key of ``role``; store its sha256 and prefix. The returned ``key`` is never stored."""
    role_rank(role)
    key = generate_key()
    with session_scope(engine, write=True) as session:
        row = ApiKey(name=(name or f"{role} key").strip()[:200] or f"{role} key", role=role,
                     prefix=key[:len(KEY_PREFIX) + SHOWN_CHARS], key_sha256=hash_key(key))
        session.add(row)
        session.flush()
        return CreatedKey(_info(row), key)


def list_keys(engine: Engine, *, include_revoked: bool = True) -> list[KeyInfo]:
    """Every key by id (revoked ones too unless ``include_revoked=False``)."""
    with session_scope(engine) as session:
        q = select(ApiKey).order_by(ApiKey.id)
        if not include_revoked:
            q = q.where(ApiKey.revoked_at.is_(None))
        return [_info(r) for r in session.scalars(q)]


def revoke_key(engine: Engine, key_id: int) -> KeyInfo:
    """Revoke key ``key_id`` (idempotent: a revoked key keeps its first revocation time).

    Raises
    ------
    LookupError
        No key has this id.
    """
    with session_scope(engine, write=True) as session:
        row = session.get(ApiKey, key_id)
        if row is None:
            raise LookupError(f"no API key with id {key_id}")
        if row.revoked_at is None:
            row.revoked_at = utcnow()
        session.flush()
        return _info(row)


def verify_key(engine: Engine, key: str) -> KeyInfo | None:
    """The active key matching the plain ``key``, else None (unknown, malformed or revoked)."""
    if not key or not key.startswith(KEY_PREFIX) or len(key) > 200:
        return None
    with session_scope(engine) as session:
        row = session.scalars(select(ApiKey).where(ApiKey.key_sha256 == hash_key(key))).one_or_none()
        if row is None or row.revoked_at is not None:
            return None
        return _info(row)
