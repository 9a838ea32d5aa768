"""Fixtures of the job, calibration, prediction and serve tests (a pytest plugin:
``pytest_plugins = ["tests.service.conftest_jobs"]``; helpers in ``jobs_support.py``).

Built on ``tests/service/conftest.py`` (``backend``, ``pg_server``, ``pg_session_url``). Databases hold a few
of the bundled bench runs (``RUN_LABELS``: six runs at two strut lengths -- a 2-parameter fit is ~2 s):

- ``jobs_url`` / ``jobs_engine``: per test, on each backend (SQLite: a copy of a session template; PostgreSQL:
  the session database emptied -- service and procrastinate tables too -- and the runs ingested);
- ``calibrated``: per module and backend, a database with the runs and one succeeded calibration
  (read-only tests: predictions, maps);
- ``jobs_settings``, ``jobs_app`` / ``jobs_client`` (the app with its job runner: in-process on SQLite,
  procrastinate on PostgreSQL), ``api_keys``, ``fresh_pg`` (a new PostgreSQL database for worker subprocesses).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import Engine

from service.app import create_app
from service.auth import create_key
from service.calibrations import CalibrationRequest, run_calibration
from service.db import make_engine
from service.migrate import upgrade
from service.settings import Settings
from tests.service.jobs_support import FAST_VARY, Calibrated, clear_all, fast_settings, ingest_labels


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated SQLite file with the :data:`RUN_LABELS` runs (copied per test)."""
    path = tmp_path_factory.mktemp("jobs-template") / "template.db"
    url = f"sqlite:///{path}"
    upgrade(url)
    engine = make_engine(url)
    try:
        ingest_labels(engine)
    finally:
        engine.dispose()
    return path


@pytest.fixture
def jobs_url(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> str:
    """A database at head with the :data:`RUN_LABELS` runs and nothing else, on each backend."""
    if backend == "sqlite":
        path = tmp_path / "jobs.db"
        shutil.copy(request.getfixturevalue("sqlite_template"), path)
        return f"sqlite:///{path}"
    url = request.getfixturevalue("pg_session_url")
    engine = make_engine(url)
    try:
        clear_all(engine)
        ingest_labels(engine)
    finally:
        engine.dispose()
    return url


@pytest.fixture
def jobs_engine(jobs_url: str) -> Iterator[Engine]:
    engine = make_engine(jobs_url)
    yield engine
    engine.dispose()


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


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def calibrated(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Calibrated]:
    """Per module and backend: the runs and one 2-parameter calibration (read-only tests)."""
    if request.param == "sqlite":
        path = tmp_path_factory.mktemp("calibrated") / "cal.db"
        shutil.copy(request.getfixturevalue("sqlite_template"), path)
        url, server = f"sqlite:///{path}", None
    else:
        server = request.getfixturevalue("pg_server")
        url = server.create("cal")
        upgrade(url)
    engine = make_engine(url)
    try:
        if server is not None:
            ingest_labels(engine)
        cid = run_calibration(engine, CalibrationRequest(gear="bench-uav", vary=FAST_VARY))
    finally:
        engine.dispose()
    yield Calibrated(url, request.param, cid)
    if server is not None:
        server.drop(url)


@pytest.fixture
def fresh_pg(pg_server: object) -> Iterator[str]:
    """A new PostgreSQL database at head, without data (dropped afterwards): for worker subprocess tests."""
    url = pg_server.create("w")  # type: ignore[attr-defined]
    upgrade(url)
    yield url
    pg_server.drop(url)  # type: ignore[attr-defined]
