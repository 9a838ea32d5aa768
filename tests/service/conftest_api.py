"""Fixtures of the REST API tests (a pytest plugin: ``pytest_plugins = ["tests.service.conftest_api"]``).

Built on the database fixtures of ``tests/service/conftest.py`` (``db_url``/``engine``, parametrised over
SQLite and PostgreSQL): ``api_settings``, ``app`` (``create_app`` on the test database), ``client`` (a
``TestClient``), ``keys`` (one API key per role), ``live_server`` (the app under a real uvicorn on a free
loopback port) and small synthetic bench records (``records``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import Engine, text

from service.app import create_app
from service.auth import create_key
from service.settings import Settings
from tests.service.api_support import DURATION, FS, MAX_UPLOAD, LiveServer, Records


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
                    api_key_cache_s=0.0,
                    upload_chunk_bytes=64 * 1024)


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
