"""Fixtures shared by the service tests; each folder's ``conftest.py`` adds the fixtures only its tests use.

Databases: every database test runs on SQLite and on PostgreSQL. PostgreSQL: ``SHIMMYLAB_TEST_POSTGRES_URL`` (an
admin URL; default ``postgresql+psycopg://postgres@127.0.0.1:5432/postgres``). Each test session (each
pytest-xdist worker) creates its own uniquely named database and drops it at the end. When the server cannot be
reached the PostgreSQL variants are skipped with the reason -- except in CI (``CI`` set), where that is a failure.

The app on the test database (``api/``, ``web/`` and the registry, exclusion and rate-limit tests here; helpers in
``api_support.py``): ``api_settings``, ``make_app``, ``app``, ``client`` (a ``TestClient``), ``keys`` (one API key
per role), ``live_server`` (the app under a real uvicorn on a free loopback port) and small synthetic bench records
(``records``).

Databases holding a few of the bundled bench runs (``api/`` and ``jobs/``; helpers in ``jobs_support.py``;
``RUN_LABELS``: six runs at two strut lengths -- a 2-parameter fit is ~2 s): ``jobs_url`` / ``jobs_engine`` per
test, on each backend (SQLite: a copy of a session template; PostgreSQL: a new database cloned from a session
template, ``CREATE DATABASE ... TEMPLATE``); ``jobs_settings``, ``jobs_app`` / ``jobs_client`` (the app with its
job runner: in-process on SQLite, procrastinate on PostgreSQL) and ``api_keys``. ``bench_db_url``: the same with
every bundled bench run (the manifest, 12 runs).

The templates are built once per session (the runs ingested, or the migrations applied, once); each test gets a
copy, so it sees exactly what a fresh ingest or upgrade would give. The cloned PostgreSQL databases are dropped at
the end of the session (a ``DROP DATABASE`` forces a checkpoint: one per test would cost more than the clone).
"""

from __future__ import annotations

import os
import queue
import shutil
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url

from service.app import create_app
from service.auth import create_key
from service.db import make_engine
from service.ingest import ingest_manifest
from service.migrate import upgrade
from service.settings import Settings
from tests.service.api_support import DURATION, FS, MAX_UPLOAD, LiveServer, Records
from tests.service.jobs_support import fast_settings, ingest_labels

DEFAULT_PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
#: The bundled bench runs of this checkout, with their manifest.
BENCH = Path(__file__).resolve().parents[2] / "data" / "bench"
TABLES = ("features", "raw_samples", "runs", "gears")


def _admin_url() -> str:
    return os.environ.get("SHIMMYLAB_TEST_POSTGRES_URL") or DEFAULT_PG_URL


class PostgresServer:
    """Creates and drops uniquely named databases on the test server.

    A ``DROP DATABASE`` waits for a checkpoint of the whole server (seconds when other sessions wrote much):
    :meth:`release` drops in a background thread, off the tests' path; :meth:`close` waits for those drops and
    drops whatever is left.
    """

    def __init__(self, admin_url: str) -> None:
        self.admin_url = make_url(admin_url).set(drivername="postgresql+psycopg")
        self.admin = create_engine(self.admin_url, isolation_level="AUTOCOMMIT", pool_pre_ping=True)
        self.created: list[str] = []
        self._lock = threading.Lock()
        self._released: queue.Queue[str | None] = queue.Queue()
        self._dropper: threading.Thread | None = None

    def _new(self, tag: str, template: str | None = None) -> str:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        name = f"shimmylab_test_{tag}_{worker}_{uuid.uuid4().hex[:8]}"
        with self.admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else "")))
        with self._lock:
            self.created.append(name)
        return self.admin_url.set(database=name).render_as_string(hide_password=False)

    def create(self, tag: str) -> str:
        return self._new(tag)

    def clone(self, template_url: str, tag: str) -> str:
        """A new database, a copy of ``template_url``'s (which must have no open connection)."""
        return self._new(tag, make_url(template_url).database)

    def _drop(self, name: str) -> None:
        with self.admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        with self._lock:
            if name in self.created:
                self.created.remove(name)

    def drop(self, url: str) -> None:
        self._drop(make_url(url).database)

    def release(self, url: str) -> None:
        """Drop the database in the background (its connections are closed by force)."""
        with self._lock:
            if self._dropper is None:
                self._dropper = threading.Thread(target=self._drop_released, name="pg-drop", daemon=True)
                self._dropper.start()
        self._released.put(make_url(url).database)

    def _drop_released(self) -> None:
        while (name := self._released.get()) is not None:
            try:
                self._drop(name)
            except Exception:  # noqa: BLE001 -- close() drops it
                pass

    def close(self) -> None:
        if self._dropper is not None:
            self._released.put(None)
            self._dropper.join()
        for name in list(self.created):
            self._drop(name)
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


def copy_sqlite(template: Path, path: Path) -> str:
    """Copy the SQLite file ``template`` (closed: no write-ahead log left beside it) to ``path``; its URL."""
    assert not template.with_name(template.name + "-wal").exists(), f"{template} is still open"
    shutil.copy(template, path)
    return f"sqlite:///{path}"


@pytest.fixture(scope="session")
def sqlite_head_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An empty SQLite file at the head revision (copied per test: the migrations run once per session)."""
    path = tmp_path_factory.mktemp("head-template") / "head.db"
    upgrade(f"sqlite:///{path}")
    return path


@pytest.fixture
def db_url(backend: str, tmp_path, request: pytest.FixtureRequest) -> str:
    """URL of an empty database at the head revision, on each backend."""
    if backend == "sqlite":
        return copy_sqlite(request.getfixturevalue("sqlite_head_template"), tmp_path / "shimmylab.db")
    url = request.getfixturevalue("pg_session_url")
    engine = make_engine(url)
    try:
        _truncate(engine)
    finally:
        engine.dispose()
    return url


def _engine_on(url: str) -> Iterator[Engine]:
    """An engine on ``url`` for a fixture to yield from, disposed when the fixture ends."""
    engine = make_engine(url)
    try:
        yield engine
    finally:
        engine.dispose()


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    yield from _engine_on(db_url)


@pytest.fixture
def empty_db_url(backend: str, tmp_path, request: pytest.FixtureRequest) -> Iterator[str]:
    """URL of a fresh database without any migration applied, on each backend."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'empty.db'}"
        return
    server: PostgresServer = request.getfixturevalue("pg_server")
    url = server.create("m")
    yield url
    server.release(url)


@pytest.fixture
def settings() -> Settings:
    return Settings(max_upload_bytes=50 * 1024 * 1024)


def row_counts(engine: Engine) -> dict[str, int]:
    """Rows per table of the schema."""
    with engine.connect() as conn:
        return {t: conn.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar_one() for t in TABLES}


# ----------------------------------------------------------------------------------------- the app on the test database


@pytest.fixture(scope="session")
def records(tmp_path_factory: pytest.TempPathFactory) -> Records:
    from calibration.gear import load_gear
    from calibration.synth import synth_record

    samples, _ = synth_record(load_gear("bench-uav"), 0.17, 10.0, fs=FS, duration=DURATION, seed=1)
    return Records(samples=samples, directory=tmp_path_factory.mktemp("api-records"))


def clear_service_tables(engine: Engine) -> None:
    """Empty the service tables the database fixtures do not truncate (PostgreSQL's shared database)."""
    if engine.dialect.name == "postgresql":
        with engine.begin() as conn:
            conn.execute(text("TRUNCATE api_keys RESTART IDENTITY CASCADE"))


@pytest.fixture
def api_settings(db_url: str) -> Settings:
    """Test settings: a 2 MiB upload limit, no rate limits, no key cache (revocations act at once)."""
    return Settings(database_url=db_url, max_upload_bytes=MAX_UPLOAD, upload_rate_limit_per_minute=0,
                    rate_limit_per_minute=0, expensive_rate_limit_per_minute=0, gear_rate_limit_per_minute=0,
                    api_key_cache_s=0.0, upload_chunk_bytes=64 * 1024)


@pytest.fixture
def make_app(engine: Engine, api_settings: Settings) -> Callable[..., FastAPI]:
    """``make_app(**setting_overrides)``: an app on the test database."""
    clear_service_tables(engine)

    def make(**overrides: object) -> FastAPI:
        settings = api_settings.model_copy(update=overrides) if overrides else api_settings
        return create_app(settings, engine=engine)

    return make


@pytest.fixture
def app(make_app: Callable[..., FastAPI]) -> FastAPI:
    return make_app()


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


@pytest.fixture
def keys(engine: Engine, make_app: Callable[..., FastAPI]) -> dict[str, str]:
    """One plain API key per role: ``{"reader": "shm_...", "uploader": ..., "admin": ...}``."""
    return {role: create_key(engine, role=role, name=f"test {role}").key for role in ("reader", "uploader", "admin")}


@pytest.fixture
def live_server(app: FastAPI) -> Iterator[LiveServer]:
    with LiveServer(app) as server:
        yield server


# -------------------------------------------------------------------------------------------- databases with bench runs


def _ingest_into(url: str, load: Callable[[Engine], object]) -> None:
    engine = make_engine(url)
    try:
        load(engine)
    finally:
        engine.dispose()


def _ingest_manifest(engine: Engine) -> None:
    outcomes = ingest_manifest(engine, BENCH)
    assert all(o.error is None for o in outcomes), [o.error for o in outcomes if o.error]


def _sqlite_template(tmp_path_factory: pytest.TempPathFactory, name: str, fill: Callable[[Engine], object]) -> Path:
    """A migrated SQLite file filled by ``fill``, made once per session."""
    path = tmp_path_factory.mktemp(f"{name}-template") / f"{name}.db"
    url = f"sqlite:///{path}"
    upgrade(url)
    _ingest_into(url, fill)
    return path


def _pg_template(server: PostgresServer, prefix: str, fill: Callable[[Engine], object]) -> str:
    """A PostgreSQL database at head filled by ``fill``, made once per session."""
    url = server.create(prefix)
    upgrade(url)
    _ingest_into(url, fill)
    return url


def _template_fixtures(name: str, prefix: str, fill: Callable[[Engine], object], holding: str, url_name: str) -> tuple[
        Callable[..., Path], Callable[..., str], Callable[..., Iterator[str]]]:
    """The fixtures of one kind of filled database: the session's SQLite template file, the session's PostgreSQL
    template database, and a per-test copy on each backend (the file copied, the database cloned and dropped
    afterwards), named ``sqlite_<name>_template``, ``pg_<name>_template`` and ``url_name``. ``holding`` words what
    they hold, for their docstrings."""
    sqlite_name, pg_name = f"sqlite_{name}_template", f"pg_{name}_template"

    def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
        return _sqlite_template(tmp_path_factory, name, fill)

    def pg_template(pg_server: PostgresServer) -> str:
        return _pg_template(pg_server, f"t{prefix}", fill)

    def database_url(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[str]:
        if backend == "sqlite":
            yield copy_sqlite(request.getfixturevalue(sqlite_name), tmp_path / f"{prefix}.db")
            return
        server: PostgresServer = request.getfixturevalue("pg_server")
        url = server.clone(request.getfixturevalue(pg_name), prefix)
        yield url
        server.release(url)

    sqlite_template.__doc__ = f"A migrated SQLite file with {holding} (copied per test)."
    pg_template.__doc__ = f"A PostgreSQL database at head with {holding} (cloned per test)."
    database_url.__doc__ = f"A database at head with {holding} and nothing else, on each backend."
    return (pytest.fixture(scope="session", name=sqlite_name)(sqlite_template),
            pytest.fixture(scope="session", name=pg_name)(pg_template),
            pytest.fixture(name=url_name)(database_url))


sqlite_jobs_template, pg_jobs_template, jobs_url = _template_fixtures(
    "jobs", "j", ingest_labels, "the :data:`RUN_LABELS` runs", "jobs_url")
sqlite_bench_template, pg_bench_template, bench_db_url = _template_fixtures(
    "bench", "b", _ingest_manifest, "every bundled bench run (``data/bench/manifest.json``)", "bench_db_url")


@pytest.fixture
def jobs_engine(jobs_url: str) -> Iterator[Engine]:
    yield from _engine_on(jobs_url)


@pytest.fixture
def jobs_settings(jobs_url: str) -> Settings:
    """Fast settings, but the in-process schedule timer every 60 s: the tests tick by hand (with made-up times)."""
    return fast_settings(jobs_url, schedule_tick_s=60)


@pytest.fixture
def jobs_app(jobs_engine: Engine, jobs_settings: Settings) -> FastAPI:
    return create_app(jobs_settings, engine=jobs_engine)


@pytest.fixture
def jobs_client(jobs_app: FastAPI) -> Iterator[TestClient]:
    with TestClient(jobs_app) as client:
        yield client


@pytest.fixture
def api_keys(jobs_engine: Engine) -> dict[str, str]:
    """``{"reader": ..., "uploader": ..., "admin": ...}`` plain keys."""
    return {role: create_key(jobs_engine, role=role, name=f"test {role}").key
            for role in ("reader", "uploader", "admin")}
