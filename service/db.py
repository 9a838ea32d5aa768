"""Database engine and sessions: SQLite (embedded default) or PostgreSQL through psycopg 3.

SQLite connections get, on connect:

- ``PRAGMA foreign_keys=ON`` (SQLite ignores foreign keys otherwise);
- ``PRAGMA journal_mode=WAL`` for file databases: readers do not block the writer and vice versa;
- ``PRAGMA busy_timeout`` from :attr:`Settings.sqlite_busy_timeout_ms`: a writer waits for the lock;
- ``PRAGMA synchronous=NORMAL`` (durable in WAL mode except for the last commits on power loss).

The pysqlite driver's own transaction handling is switched off and SQLAlchemy emits ``BEGIN`` itself
(the SQLAlchemy-documented recipe), so that SAVEPOINTs and transactional DDL work. The BEGIN mode comes
from the execution option ``sqlite_begin`` (``"DEFERRED"`` by default): writers that read before they
write -- an ingestion checks for an existing run first -- use :func:`writer` (``BEGIN IMMEDIATE``), which
takes the write lock up front. A deferred transaction that reads and then tries to write after another
writer committed fails at once with "database is locked"; the busy timeout does not help it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

from service.settings import Settings, get_settings, normalise_database_url

_SQLITE_BEGIN_MODES = {"DEFERRED", "IMMEDIATE", "EXCLUSIVE"}


def _is_sqlite(url: URL) -> bool:
    return url.get_backend_name() == "sqlite"


def _sqlite_file(url: URL) -> Path | None:
    """The database file of a SQLite URL, or None for in-memory databases."""
    database = url.database or ""
    if database in ("", ":memory:") or database.startswith("file::memory:") or url.query.get("mode") == "memory":
        return None
    if database.startswith("file:"):
        database = database[5:].split("?", 1)[0]
    return Path(database)


def make_engine(url: str | URL | None = None, *, settings: Settings | None = None, **kwargs: Any) -> Engine:
    """Create an engine for ``url`` (default: the settings' ``database_url``).

    For a SQLite file the parent directory is created (``./var/`` for the default URL) and the pragmas
    of this module's docstring are applied to every connection. Extra keyword arguments go to
    :func:`sqlalchemy.create_engine`.
    """
    settings = settings or get_settings()
    raw = url if url is not None else settings.database_url
    parsed = make_url(normalise_database_url(raw) if isinstance(raw, str) else raw)
    kwargs.setdefault("echo", settings.database_echo)
    if _is_sqlite(parsed):
        path = _sqlite_file(parsed)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        connect_args = dict(kwargs.pop("connect_args", {}))
        connect_args.setdefault("check_same_thread", False)
        engine = create_engine(parsed, connect_args=connect_args, **kwargs)
        _configure_sqlite(engine, busy_timeout_ms=settings.sqlite_busy_timeout_ms, wal=path is not None)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    return create_engine(parsed, **kwargs)


def _configure_sqlite(engine: Engine, *, busy_timeout_ms: int, wal: bool) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Leave transaction control to SQLAlchemy (BEGIN emitted in _on_begin below).
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
            cursor.execute("PRAGMA foreign_keys = ON")
            if wal:
                cursor.execute("PRAGMA journal_mode = WAL")
                cursor.execute("PRAGMA synchronous = NORMAL")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        mode = str(conn.get_execution_options().get("sqlite_begin", "DEFERRED")).upper()
        if mode not in _SQLITE_BEGIN_MODES:
            raise ValueError(f"sqlite_begin={mode!r}: expected one of {sorted(_SQLITE_BEGIN_MODES)}")
        conn.exec_driver_sql(f"BEGIN {mode}")


def writer(engine: Engine) -> Engine:
    """The same engine with write transactions that lock up front (``BEGIN IMMEDIATE`` on SQLite).

    A no-op on PostgreSQL, where row locks and the unique constraints serialise concurrent writers.
    """
    return engine.execution_options(sqlite_begin="IMMEDIATE")


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """A session factory bound to ``engine``; objects stay readable after commit."""
    return sessionmaker(bind=engine, expire_on_commit=False)


@contextmanager
def session_scope(engine: Engine, *, write: bool = False) -> Iterator[Session]:
    """One transaction: commit on success, roll back on any exception.

    ``write=True`` takes the SQLite write lock at BEGIN (see :func:`writer`).
    """
    bind = writer(engine) if write else engine
    with Session(bind, expire_on_commit=False) as session, session.begin():
        yield session


def is_sqlite(engine: Engine) -> bool:
    """True when ``engine`` talks to SQLite."""
    return engine.dialect.name == "sqlite"
