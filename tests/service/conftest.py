"""Database fixtures for the service tests: every database test runs on SQLite and on PostgreSQL.

PostgreSQL: ``SHIMMYLAB_TEST_POSTGRES_URL`` (an admin URL; default
``postgresql+psycopg://postgres@127.0.0.1:5432/postgres``). Each test session (each pytest-xdist worker) creates
its own uniquely named database and drops it at the end. When the server cannot be reached the PostgreSQL
variants are skipped with the reason -- except in CI (``CI`` set), where that is a failure.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url

from service.db import make_engine
from service.migrate import upgrade
from service.settings import Settings

DEFAULT_PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
TABLES = ("features", "raw_samples", "runs", "gears")


def _admin_url() -> str:
    return os.environ.get("SHIMMYLAB_TEST_POSTGRES_URL") or DEFAULT_PG_URL


class PostgresServer:
    """Creates and drops uniquely named databases on the test server."""

    def __init__(self, admin_url: str) -> None:
        self.admin_url = make_url(admin_url).set(drivername="postgresql+psycopg")
        self.admin = create_engine(self.admin_url, isolation_level="AUTOCOMMIT", pool_pre_ping=True)
        self.created: list[str] = []

    def create(self, tag: str) -> str:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        name = f"shimmylab_test_{tag}_{worker}_{uuid.uuid4().hex[:8]}"
        with self.admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        self.created.append(name)
        return self.admin_url.set(database=name).render_as_string(hide_password=False)

    def drop(self, url: str) -> None:
        name = make_url(url).database
        with self.admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        if name in self.created:
            self.created.remove(name)

    def close(self) -> None:
        for name in list(self.created):
            with self.admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        self.admin.dispose()


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PostgresServer]:
    url = _admin_url()
    try:
        server = PostgresServer(url)
        with server.admin.connect() as conn:
            conn.execute(text("SELECT 1"))
    except Exception as exc:  # connection refused, auth, driver
        shown = make_url(url).render_as_string(hide_password=True)
        if os.environ.get("CI"):
            pytest.fail(f"PostgreSQL at {shown} is not reachable in CI: {exc}")
        pytest.skip(f"PostgreSQL at {shown} not reachable ({type(exc).__name__}); set SHIMMYLAB_TEST_POSTGRES_URL")
    yield server
    server.close()


@pytest.fixture(scope="session")
def pg_session_url(pg_server: PostgresServer) -> str:
    """A database migrated to head, shared by the tests of this session (emptied before each)."""
    url = pg_server.create("s")
    upgrade(url)
    return url


def _truncate(engine: Engine) -> None:
    """Empty every table of the shared database but Alembic's (api keys, jobs and schedules included: a test
    that lists them must see only its own)."""
    with engine.begin() as conn:
        names = conn.execute(text("SELECT tablename FROM pg_tables WHERE schemaname = current_schema() "
                                  "AND tablename <> 'alembic_version'")).scalars().all()
        quoted = ", ".join('"' + n + '"' for n in names)
        conn.execute(text(f"TRUNCATE {quoted} RESTART IDENTITY CASCADE"))


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def db_url(backend: str, tmp_path, request: pytest.FixtureRequest) -> str:
    """URL of an empty database at the head revision, on each backend."""
    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'shimmylab.db'}"
        upgrade(url)
        return url
    url = request.getfixturevalue("pg_session_url")
    engine = make_engine(url)
    try:
        _truncate(engine)
    finally:
        engine.dispose()
    return url


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    eng = make_engine(db_url)
    yield eng
    eng.dispose()


@pytest.fixture
def empty_db_url(backend: str, tmp_path, request: pytest.FixtureRequest) -> Iterator[str]:
    """URL of a fresh database without any migration applied, on each backend."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'empty.db'}"
        return
    server: PostgresServer = request.getfixturevalue("pg_server")
    url = server.create("m")
    yield url
    server.drop(url)


@pytest.fixture
def settings() -> Settings:
    return Settings(max_upload_bytes=50 * 1024 * 1024)


def row_counts(engine: Engine) -> dict[str, int]:
    """Rows per table of the schema."""
    with engine.connect() as conn:
        return {t: conn.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar_one() for t in TABLES}
